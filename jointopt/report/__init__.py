"""Reports: plan.json (``plan_json``: the records of plan.json), summary.md, the printable implant
(``printable``), the one atomic output writer (``outdir``), plots, the comparison of methods and the G-code
check of a slicer's output."""
