"""Populations of volunteers: measured prone-to-supine landmark motion, twins of their breasts, and the diagnosis."""
