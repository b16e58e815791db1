"""The Snakemake planner: plain, tested Python that ``workflow/rules/common.smk`` calls.

:mod:`.plan` (the study config checked, the data root checked, the grid expanded into the
label tables, caches and points the rules expand over; rule resources), :mod:`.args` (each
stage's command-line flags from the config). The top layer: it knows every stage's
configuration, and no stage imports it.
"""
