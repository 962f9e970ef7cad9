"""The command line: one thin module per verb, each with `register(app)` and an `ORDER`."""
