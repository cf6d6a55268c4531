"""Alembic environment of the pickbrain store.

The database URL is, in order: `config.attributes["url"]` (set by `service.store.db.upgrade`),
the `DATABASE_URL` environment variable, `sqlalchemy.url` of alembic.ini.
"""
import os
from logging.config import fileConfig

from alembic import context
from sqlalchemy import create_engine, pool

from service.store.models import Base

config = context.config

# A program that drives Alembic with alembic.ini (tests, the CLI) keeps its own logging by setting this false.
if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = Base.metadata


def _url() -> str:
    url = (
        config.attributes.get("url")
        or os.environ.get("DATABASE_URL")
        or config.get_main_option("sqlalchemy.url")
    )
    if not url:
        raise RuntimeError("no database URL: set DATABASE_URL or sqlalchemy.url in alembic.ini")
    return url


# SQLite cannot ALTER most things in place; batch mode rebuilds the table (a no-op wrapper elsewhere).
_OPTIONS = dict(target_metadata=target_metadata, render_as_batch=True, compare_type=True)


def run_migrations_offline() -> None:
    context.configure(url=_url(), literal_binds=True, dialect_opts={"paramstyle": "named"}, **_OPTIONS)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    # A plain engine: the service's engine turns SQLite foreign keys on, and batch table rebuilds
    # (drop and re-create a referenced table) must run without them.
    engine = create_engine(_url(), poolclass=pool.NullPool)
    try:
        with engine.connect() as connection:
            context.configure(connection=connection, **_OPTIONS)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
