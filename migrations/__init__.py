"""Alembic migrations of the service (an importable package, shipped in the wheel).

Run them with ``modnn migrate`` or :func:`service.storage.migrate.upgrade`; the
location is found with importlib, so no ``alembic.ini`` is needed. A new table is a
new file in ``versions/`` (``alembic revision`` via :func:`service.storage.migrate.alembic_config`).
"""
