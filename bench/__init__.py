"""LOOP's benchmarks (`make bench`, `python -m bench [NAME ...] [--quick]`).

A benchmark is a function in a ``bench/bench_<topic>.py`` module, decorated with
:func:`bench.harness.benchmark`; it takes ``quick: bool`` and returns a dict of figures
(``{"figure name": number or str}``). Figures that compare are ratios measured side by side in
the same run. Results go to ``bench/results/<name>.json`` and the tables of BENCHMARKS.md.
"""
