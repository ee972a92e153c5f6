"""What a run found, in words: the report's stand card facts and the closing summary of ``forestseg run``."""
from __future__ import annotations


#: The survey's ground sources (forestseg.preprocessing.survey.GROUND_SOURCES) in a forester's words.
GROUND_WORDS = {"class 2": "the files' ground class (2)",
                "CSF": "CSF (cloth simulation), the files have no ground class",
                "class 2 where present, else CSF": "the files' ground class (2) where they have one, else CSF",
                "HeightAboveGround field": "the files' HeightAboveGround (already height-normalised)",
                "trees alone": "none: trees alone (no ground scanned), heights above the stem bases"}


def ground_source(derived: dict, use_existing: bool = True) -> str:
    """Where the ground came from, in words: the run's one decision (``ground_source``), else what the
    inputs got one by one (``ground_from`` of each, older settings)."""
    if derived.get("ground_source"):
        return GROUND_WORDS.get(str(derived["ground_source"]), str(derived["ground_source"]))
    per_input = [i.get("ground_from") for i in derived.get("inputs", []) if i.get("ground_from")]
    if per_input and len(set(per_input)) == 1:
        return {"file": GROUND_WORDS["class 2"], "csf": "CSF (cloth simulation)"}.get(per_input[0], per_input[0])
    if per_input:
        return (f"the files' ground class for {per_input.count('file')} of {len(per_input)} inputs, "
                "CSF for the others")
    return "class 2 where present, else CSF" if use_existing else "CSF (cloth simulation)"


def layer_borders(layers, skipped: dict) -> str:
    """The layer borders detected from the profiles (not the fixed ones the user set)."""
    if layers is None:
        return "skipped" + (f" ({skipped['layers']})" if skipped.get("layers") else "")
    found = ", ".join(f"{b:.2f}" for b in layers.borders_detected)
    return f"{found} m" if found else "none detected"


def run_facts(derived: dict, resolved: dict, layers, skipped: dict, counts: dict | None = None) -> dict[str, str]:
    """The facts that say how to read a run's results: platform, ground, detected layer borders, cell, and the
    points left out of every tree for the smallness of their crowns (`counts`' ``small_crown_points``)."""
    density = float(derived.get("density_per_m2", 0.0))
    density = f"{density:,.1f}" if density >= 0.1 or density == 0 else f"{density:.1g}"  # a sparse stand is not 0.0
    facts = {"platform": f"{derived.get('platform', '?')} ({density} points/m²)",
             "ground": ground_source(derived, bool(resolved["ground"]["use_existing"])),
             "layer borders from the profiles": layer_borders(layers, skipped),
             "raster cell": f"{resolved['raster']['cell']:g} m"}
    small = int((counts or {}).get("small_crown_points", 0))
    if small:
        from ..trees.chm import MIN_TREE_POINTS, min_tree_points

        area = resolved["trees"].get("min_crown_area")
        fewest = min_tree_points(area, float(derived.get("density_per_m2", 0.0)))
        why = (f"trees.min_crown_area = {area:g} m² at {density} points/m²" if fewest > MIN_TREE_POINTS
               else "the fewest that outline a crown")
        facts["small crowns"] = (f"{small:,} points in crowns too small for a tree (fewer than {fewest:,} points: "
                                 f"{why}) are in no tree")
    for stage, why in skipped.items():
        if stage != "layers":
            facts[f"{stage} skipped"] = why
    return facts


def counted(n: int, noun: str) -> str:
    """``1 tree``, ``2,070 trees``."""
    return f"{n:,} {noun}{'' if n == 1 else 's'}"


def closing_summary(out_dir, counts: dict, facts: dict, elapsed: float, tiles: str = "") -> list[str]:
    """The lines ``forestseg run`` ends with: what was found, how to read it, and every file written."""
    from pathlib import Path

    out_dir = Path(out_dir)
    written = sorted((p.name + "/" if p.is_dir() else p.name) for p in out_dir.iterdir()
                     if not p.name.startswith(".")) if out_dir.is_dir() else []
    lines = [f"{counted(counts.get('points', 0), 'point')}, {counted(counts.get('trees', 0), 'tree')}{tiles}; "
             f"{elapsed:.1f} s"]
    lines += [f"{key}: {value}" for key, value in facts.items() if not key.endswith(" skipped")]  # warned apart
    lines.append(f"wrote {len(written)} files in {out_dir}: {', '.join(written)}")
    lines.append(f"report: {out_dir / 'report.html'}")
    return lines
