"""Database tables (SQLAlchemy 2 ORM). The migrations in ``migrations/versions`` create them.

- ``policies``: every distinct pass/fail rule ever used, once (keyed by its digest).
- ``panels``: one row per revision of a serial's defect map, with its ISO class and the ISO-only
  decision under the policy in force when it was registered.
- ``jobs``: correction requests; a finished job holds the metrics, the decision and the policy
  it was made under, and the artifacts it wrote. A partial unique index allows at most one
  queued or running job per panel.
"""

from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy import JSON, Boolean, DateTime, ForeignKey, Index, Integer, String, Text, UniqueConstraint, text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

__all__ = ["Base", "Policy", "Panel", "Job", "JOB_STATES", "ACTIVE_STATES", "utcnow"]

JOB_STATES = ("queued", "running", "succeeded", "failed")
ACTIVE_STATES = ("queued", "running")


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator):
    """Stored as naive UTC (SQLite keeps no zone), returned as aware UTC."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(timezone.utc).replace(tzinfo=None)
        return value

    def process_result_value(self, value, dialect):
        return None if value is None else value.replace(tzinfo=timezone.utc)


class Base(DeclarativeBase):
    pass


class Policy(Base):
    __tablename__ = "policies"
    __table_args__ = (UniqueConstraint("digest", name="uq_policies_digest"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    digest: Mapped[str] = mapped_column(String(64))
    rule: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Panel(Base):
    __tablename__ = "panels"
    __table_args__ = (
        UniqueConstraint("serial", "revision", name="uq_panels_serial_revision"),
        UniqueConstraint("serial", "map_digest", name="uq_panels_serial_map"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    serial: Mapped[str] = mapped_column(String(64), index=True)
    revision: Mapped[int] = mapped_column(Integer)
    lot: Mapped[str] = mapped_column(String(64), index=True)
    geometry: Mapped[str] = mapped_column(String(64))
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    map_digest: Mapped[str] = mapped_column(String(64))
    defect_map: Mapped[str] = mapped_column(Text)  # canonical JSON (DefectMap.to_bytes('json'))
    iso_class: Mapped[str] = mapped_column(String(16), index=True)
    classification: Mapped[dict] = mapped_column(JSON)
    iso_pass: Mapped[bool] = mapped_column(Boolean)
    iso_policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    iso_policy: Mapped[Policy] = relationship(lazy="joined", innerjoin=True)


_ACTIVE = text("status IN ({})".format(", ".join(f"'{state}'" for state in ACTIVE_STATES)))


class Job(Base):
    __tablename__ = "jobs"
    # At most one queued or running job per panel, whoever inserts it (migration 0002).
    __table_args__ = (Index("uq_jobs_one_active_per_panel", "panel_id", unique=True,
                            sqlite_where=_ACTIVE, postgresql_where=_ACTIVE),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    panel_id: Mapped[int] = mapped_column(ForeignKey("panels.id"), index=True)
    status: Mapped[str] = mapped_column(String(16), index=True, default="queued")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    spec: Mapped[dict] = mapped_column(JSON)  # the correction settings and geometry, as requested
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"))
    worker_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    lease_until: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True, index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    passed: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    decision: Mapped[dict | None] = mapped_column(JSON, nullable=True)

    policy: Mapped[Policy] = relationship(lazy="joined", innerjoin=True)
