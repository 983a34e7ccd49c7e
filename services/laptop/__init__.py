"""The analysis laptop's tools: `bellabot list`, `echo`, `hz`, `record`, `replay` and `report`.

Pure helpers live in their own modules (key catalog, display, rates, roster, MCAP bags, report);
`commands` holds the typer command functions, the imperative shell around them.
"""
