"""Alembic environment, driven from code (:func:`defectfix.service.core.db.alembic_config`).

The caller passes an open connection in ``config.attributes['connection']``; PostgreSQL takes an
advisory lock first so that servers starting together migrate one after the other.
"""

from alembic import context
from sqlalchemy import create_engine, text

from defectfix.service.models import Base

_LOCK_ID = 0x0DEFEC7F1


def _run(connection):
    if connection.dialect.name == "postgresql":
        connection.execute(text("SELECT pg_advisory_xact_lock(:id)"), {"id": _LOCK_ID})
    context.configure(connection=connection, target_metadata=Base.metadata,
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


connection = context.config.attributes.get("connection")
if connection is not None:
    _run(connection)
else:
    engine = create_engine(context.config.get_main_option("sqlalchemy.url"))
    with engine.begin() as conn:
        _run(conn)
    engine.dispose()
