"""Alembic migrations of the lab database (applied by ``server.db.migrate``)."""
