"""Mechanical tests of specimens: measured force curves, FE models of the test, and their diagnosis."""
