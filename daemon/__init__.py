"""The running service and the command line: wiring, storage, API, CLI."""
