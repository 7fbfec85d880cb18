"""Alembic environment: runs on the connection handed over by :func:`services.job_store.migrate`."""

from alembic import context

from services.models import Base

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
