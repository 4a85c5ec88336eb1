"""Side-by-side benchmarks against peers; ``make bench`` runs them all (``python -m benchmarks``).

Each module here has a ``main(argv: list[str]) -> None`` that prints its own table; results and
the command that produced them are recorded in docs/benchmarks.md.
"""
