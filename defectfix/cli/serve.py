"""``defectfix serve``: the factory yield REST service (FastAPI + uvicorn)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

__all__ = ["register"]


class Backend(str, Enum):
    process = "process"
    dask = "dask"
    none = "none"


def serve(
    host: str = typer.Option("127.0.0.1", help="Address to listen on."),
    port: int = typer.Option(8000, min=0, max=65535, help="Port to listen on."),
    database_url: Optional[str] = typer.Option(
        None, help="SQLAlchemy URL (e.g. postgresql://user@host/db); default a SQLite file in --data-dir. "
                   "[env: DEFECTFIX_DATABASE_URL]"),
    data_dir: Optional[Path] = typer.Option(None, help="Folder of the default SQLite file and artifacts. "
                                                       "[env: DEFECTFIX_DATA_DIR; default ./defectfix-service]"),
    artifacts: Optional[Path] = typer.Option(None, "--artifacts", help="Artifact folder (default DATA_DIR/artifacts)."),
    api_keys_file: Optional[Path] = typer.Option(None, help="Write API keys, one per line."),
    read_api_keys_file: Optional[Path] = typer.Option(None, help="Read-only API keys, one per line."),
    public_read: Optional[bool] = typer.Option(None, "--public-read/--no-public-read",
                                               help="Whether reads need no key (default yes)."),
    backend: Optional[Backend] = typer.Option(None, help="Where jobs run (default process)."),
    workers: Optional[int] = typer.Option(None, min=1, help="Job processes (default 1)."),
    dask_address: Optional[str] = typer.Option(None, help="Dask scheduler for --backend dask."),
    iterations: Optional[int] = typer.Option(None, min=1, help="Solver iterations per correction case."),
    min_psnr_db: Optional[float] = typer.Option(None, help="Policy: corrected PSNR needed at every pupil."),
    iso_accept_class: Optional[str] = typer.Option(None, help="Policy: ISO class that passes alone (I-IV)."),
    log_level: str = typer.Option("info", help="uvicorn log level."),
):
    """Serve the REST API (/v1, OpenAPI at /v1/openapi.json) and the dashboard (/dashboard)."""
    import logging

    import uvicorn
    from pydantic import ValidationError

    from ..errors import DefectfixError
    from ..service.core.config import Settings
    from ..service.main import create_app

    overrides = {key: value for key, value in {
        "database_url": database_url, "data_dir": data_dir, "artifacts_dir": artifacts,
        "api_keys_file": api_keys_file, "read_api_keys_file": read_api_keys_file, "public_read": public_read,
        "worker_backend": backend.value if backend else None, "workers": workers, "dask_address": dask_address,
    }.items() if value is not None}
    try:
        settings = Settings(**overrides)
        nested = {"correction": {"iterations": iterations},
                  "policy": {"min_corrected_psnr_db": min_psnr_db, "iso_accept_class": iso_accept_class}}
        for field, values in nested.items():
            values = {k: v for k, v in values.items() if v is not None}
            if values:
                current = getattr(settings, field)
                settings = settings.model_copy(update={field: type(current)(**{**current.model_dump(), **values})})
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors())
        raise DefectfixError(f"bad service settings: {problems}") from None
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("alembic").setLevel(max(logging.WARNING, logging.getLogger().level))
    uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level)


def register(app: typer.Typer) -> None:
    """Add ``serve`` to ``app``."""
    app.command()(serve)
