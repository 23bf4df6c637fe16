"""Command-line tools: the demo runner (more to come: report, plots)."""
