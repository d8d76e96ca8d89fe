"""Reports: tables and plots built from the JSON results."""
