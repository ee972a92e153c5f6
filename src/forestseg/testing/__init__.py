"""Data for tests and benchmarks: synthetic plots with exact tree ids (:mod:`.synth`) and plots composed from
real single-tree scans (:mod:`.composite`)."""
