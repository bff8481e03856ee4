"""RGB-D captures: the canonical capture folder and the readers that convert into it."""
