"""Cross-solver validation on real data (read from ../shared/data at run time)."""
