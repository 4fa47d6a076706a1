"""``loop compare``: label, train, run the baselines, evaluate and report (paper section 4)."""

from __future__ import annotations

HELP = "the paper's comparison end to end (label, train LOOP_k, SIFT/BOLD, evaluate, report)"


def main(cfg) -> int:
    from loop_core.compare import run

    run(cfg)
    return 0
