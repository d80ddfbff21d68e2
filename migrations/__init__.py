"""Alembic migrations of the service database: the only way the schema is made or changed.

Shipped inside the package so that ``dfsm db upgrade`` finds them from any folder
(:func:`service.store.schema.alembic_config`). ``env.py`` is Alembic's environment and is not
imported by the service itself.
"""
