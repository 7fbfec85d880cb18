"""What `paampc serve` and `paampc training-service` read from the environment: ``PAAMPC_*``
variables (a flag on the command line overrides its variable). The database URL is a secret
string, so a deployment passes its password through the environment or a Secret, never on a
command line, and it is never printed."""

from __future__ import annotations

import argparse
from pathlib import Path

from pydantic import AliasChoices, Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url

from services.service import ServiceSettings


class EnvSettings(BaseSettings):
    """The service's settings from ``PAAMPC_<FIELD>`` variables; every one has a default."""

    model_config = SettingsConfigDict(env_prefix="PAAMPC_", extra="ignore")

    database_url: SecretStr | None = None
    """SQLAlchemy URL of the job store, password included (``PAAMPC_DATABASE_URL``); default:
    SQLite under the data directory."""
    data_dir: Path = Path("./paampc-data")
    """Root of the embedded defaults: the SQLite file, the dataset store and models below it."""
    store: str | None = None
    """Root of the Parquet dataset store shared by every Ray node; default ``<data_dir>/datasets``."""
    ray_address: str | None = Field(None, validation_alias=AliasChoices("PAAMPC_RAY_ADDRESS", "RAY_ADDRESS"))
    """Ray cluster to join (``PAAMPC_RAY_ADDRESS``, else Ray's own ``RAY_ADDRESS``); default: a
    local instance."""
    num_cpus: int | None = Field(None, gt=0)
    """CPUs of a local Ray instance (ignored when joining a cluster)."""
    max_in_flight: int | None = Field(None, gt=0)
    """Shards running at once; default one per CPU of the cluster."""
    max_attempts: int | None = Field(None, gt=0)
    """Attempts per shard (serve, default 3) or per training (training-service, default 2)."""
    max_trainings: int = Field(1, gt=0, le=1024)
    """Trainings running at once (serve, training-service), each a Ray task of one CPU."""
    host: str = "127.0.0.1"
    """Address `paampc serve` listens on."""
    port: int = Field(8000, gt=0, lt=65536)
    """Port `paampc serve` listens on."""
    auth: bool = False
    """Require bearer tokens (`paampc serve --auth`)."""
    access_log: bool = True
    """Log every HTTP request (uvicorn's access log) from `paampc serve`."""

    def with_flags(self, args: argparse.Namespace) -> EnvSettings:
        """These settings with every flag given on the command line in place of its variable
        (the flags default to None)."""
        given = {name: getattr(args, name) for name in type(self).model_fields if getattr(args, name, None) is not None}
        if "database_url" in given:
            given["database_url"] = SecretStr(given["database_url"])
        return self.model_copy(update=given)

    def service(self, run_training: bool = True) -> ServiceSettings:
        """The service's settings (the secret is revealed only here, to the service)."""
        return ServiceSettings(
            data_dir=self.data_dir,
            database_url=None if self.database_url is None else self.database_url.get_secret_value(),
            store=self.store,
            ray_address=self.ray_address,
            num_cpus=self.num_cpus,
            max_in_flight=self.max_in_flight,
            max_attempts=self.max_attempts or 3,
            max_trainings=self.max_trainings,
            run_training=run_training,
        )


def redacted(url: str) -> str:
    """A database URL fit for a log: its password replaced by ***."""
    return make_url(url).render_as_string(hide_password=True)
