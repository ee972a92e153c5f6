"""Reports: the self-contained HTML viewer and run report (:mod:`.html`, with ``viewer.js``,
``viewer.css`` and ``report.css`` as package data)."""
from .html import CSP, RAMP, category_rgb, viewer_html, viewer_payload, write_report, write_viewer

__all__ = ["viewer_html", "write_viewer", "write_report", "CSP", "RAMP", "category_rgb", "viewer_payload"]
