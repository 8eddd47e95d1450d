"""Stand-in for ``ram`` (xinyu1205/recognize-anything)."""
