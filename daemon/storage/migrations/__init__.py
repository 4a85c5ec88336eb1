"""Alembic migrations of the station database, shipped inside the package.

``Database.upgrade()`` runs them (no alembic.ini needed). To add one after changing the models::

    python -m mocapbench.daemon.storage.revision "what changed"   # or --check
"""
