"""Evaluation: drive route files on the stack and score them (``lead eval``)."""
