"""Verification suites: each case compares a computed value with an
independent (closed-form or published) reference."""

from .common import CaseResult, format_table

__all__ = ["CaseResult", "format_table"]
