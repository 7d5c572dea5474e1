"""``vistad sweep``: Monte-Carlo matrices of closed-loop bench runs (virtual time) on Ray.

spec (the TOML matrix) -> runner (one run through the daemon) -> engine (Ray tasks, resume)
-> results (runs.parquet / runs.csv) -> report (report.html).
"""
