"""The daemon's HTTP API (FastAPI): see daemon/api/app.py."""
