"""``loop compare``: label, train, run the baselines, evaluate and report (paper section 4)."""

from __future__ import annotations

HELP = "the paper's comparison end to end (label, train LOOP_k, SIFT/BOLD, evaluate, report)"


def main(cfg) -> int:
    from loop_core.compare import run
    from loop_core.processes import out_lock

    with out_lock(cfg.out, "compare"):  # one comparison at a time in a run folder
        run(cfg)
    return 0
