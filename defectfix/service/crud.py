"""Storage functions: every read and write of panels, jobs, decisions and yields.

Each write is one transaction (:meth:`Database.write`): it commits whole or leaves nothing.
Concurrent writers that collide on a unique key (two registrations of one serial on
PostgreSQL) retry the transaction; on SQLite writers queue for the lock instead.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import and_, case, func, or_, select
from sqlalchemy.exc import IntegrityError

from ..defects import DefectMap
from .core.db import Database
from .errors import ConflictError, NotFoundError
from .models import ACTIVE_STATES, Job, Panel, Policy, utcnow
from .policy import Decision, PassFailPolicy

__all__ = [
    "ActivePolicy",
    "ensure_policy",
    "register_panel",
    "get_panel",
    "defect_map_of",
    "list_panels",
    "latest_jobs",
    "request_correction",
    "get_job",
    "list_jobs",
    "lot_yields",
    "claim_jobs",
    "renew_leases",
    "finish_job",
    "fail_job",
    "release_jobs",
]

_RETRIES = 5


@dataclass(frozen=True)
class ActivePolicy:
    """The configured policy and the id of its stored record."""

    id: int
    rule: PassFailPolicy


def _retrying(db: Database, work):
    """Run ``work(session)`` in a write transaction, again when a unique key collided."""
    for attempt in range(_RETRIES):
        try:
            with db.write() as session:
                return work(session)
        except IntegrityError:
            if attempt == _RETRIES - 1:
                raise


def _insert(session, record) -> None:
    """Add a record and give it its id (the transaction commits later)."""
    session.add(record)
    session.flush()


def ensure_policy(db: Database, rule: PassFailPolicy) -> ActivePolicy:
    """Store `rule` unless an equal rule is stored already; return it with its id."""
    digest = rule.digest()

    def work(session):
        found = session.scalar(select(Policy).where(Policy.digest == digest))
        if found is None:
            found = Policy(digest=digest, rule=rule.model_dump(mode="json"))
            _insert(session, found)
        return ActivePolicy(found.id, rule)

    return _retrying(db, work)


# --------------------------------------------------------------------------------------------
# Panels
# --------------------------------------------------------------------------------------------


def register_panel(db: Database, *, serial: str, lot: str, geometry: str, defects: DefectMap,
                   policy: ActivePolicy) -> tuple[Panel, bool]:
    """Store a panel's defect map with its ISO class: ``(panel, created)``.

    The same serial and map again returns the stored record (``created`` False); a different map
    for a known serial is stored as the next revision.

    Raises
    ------
    ConflictError
        The same serial and map were registered under another lot or geometry.
    """
    canonical = defects.to_bytes("json").decode()
    digest = hashlib.sha256(canonical.encode()).hexdigest()
    classification = defects.classify()

    def work(session):
        found = session.scalar(select(Panel).where(Panel.serial == serial, Panel.map_digest == digest))
        if found is not None:
            if (found.lot, found.geometry) != (lot, geometry):
                raise ConflictError(
                    f"serial {serial!r} with this defect map is registered as revision {found.revision} "
                    f"in lot {found.lot!r} with geometry {found.geometry!r}, not lot {lot!r} with "
                    f"geometry {geometry!r}"
                )
            return found, False
        last = session.scalar(select(func.max(Panel.revision)).where(Panel.serial == serial)) or 0
        panel = Panel(serial=serial, revision=last + 1, lot=lot, geometry=geometry,
                      width=defects.width, height=defects.height, map_digest=digest,
                      defect_map=canonical, iso_class=classification.iso_class,
                      classification=classification.to_dict(),
                      iso_pass=policy.rule.iso_pass(classification.iso_class), iso_policy_id=policy.id)
        _insert(session, panel)
        _ = panel.iso_policy  # loaded while the session is open
        return panel, True

    return _retrying(db, work)


def _get(session, model, record_id: int, name: str):
    record = session.get(model, record_id)
    if record is None:
        raise NotFoundError(f"no {name} with id {record_id}")
    return record


def get_panel(session, panel_id: int) -> Panel:
    return _get(session, Panel, panel_id, "panel")


def defect_map_of(panel: Panel) -> DefectMap:
    """The stored map of a panel record."""
    return DefectMap.from_bytes(panel.defect_map, "json")


def _latest_revisions():
    return (select(Panel.serial, func.max(Panel.revision).label("revision"))
            .group_by(Panel.serial).subquery())


def list_panels(session, *, lot=None, serial=None, iso_class=None, iso_pass=None,
                latest_only=True, skip=0, limit=100) -> tuple[list[Panel], int]:
    """A page of panels (newest first) matching every given filter, and how many match in all."""
    query = select(Panel)
    if latest_only:
        latest = _latest_revisions()
        query = query.join(latest, and_(Panel.serial == latest.c.serial, Panel.revision == latest.c.revision))
    for column, value in ((Panel.lot, lot), (Panel.serial, serial), (Panel.iso_class, iso_class),
                          (Panel.iso_pass, iso_pass)):
        if value is not None:
            query = query.where(column == value)
    count = session.scalar(select(func.count()).select_from(query.subquery()))
    rows = session.scalars(query.order_by(Panel.id.desc()).offset(skip).limit(limit)).all()
    return list(rows), int(count)


def latest_jobs(session, panel_ids) -> dict[int, dict[str, Job]]:
    """For each panel id: its newest job (``'latest'``) and newest succeeded job (``'decided'``)."""
    out = {pid: {} for pid in panel_ids}
    if not out:
        return out
    jobs = session.scalars(select(Job).where(Job.panel_id.in_(list(out))).order_by(Job.id.desc())).all()
    for job in jobs:
        entry = out[job.panel_id]
        entry.setdefault("latest", job)
        if job.status == "succeeded":
            entry.setdefault("decided", job)
    return out


# --------------------------------------------------------------------------------------------
# Jobs
# --------------------------------------------------------------------------------------------


def request_correction(db: Database, panel_id: int, *, spec, policy: ActivePolicy) -> tuple[Job, bool]:
    """Queue a correction of one panel: ``(job, created)``; a queued or running job is returned as is.

    `spec` is a function of the panel (its geometry) returning the job's stored spec.

    The database holds at most one active job per panel (a partial unique index, migration
    0002), so concurrent requests cannot both insert: on SQLite the write lock orders them and
    the second finds the first's job; on PostgreSQL the second insert waits for the first
    transaction and fails on the index, and its retry finds the committed job. Either way every
    caller gets the one active job (``created`` False for all but one), never a 409: asking for
    a correction that is already under way is not an error.
    """
    def work(session):
        panel = get_panel(session, panel_id)
        active = session.scalar(select(Job).where(Job.panel_id == panel_id, Job.status.in_(ACTIVE_STATES))
                                .order_by(Job.id.desc()))
        if active is not None:
            return active, False
        job = Job(panel_id=panel_id, status="queued", attempts=0, spec=spec(panel), policy_id=policy.id)
        _insert(session, job)
        _ = job.policy
        return job, True

    return _retrying(db, work)


def get_job(session, job_id: int) -> Job:
    return _get(session, Job, job_id, "job")


def list_jobs(session, *, status=None, panel_id=None, skip=0, limit=100) -> tuple[list[Job], int]:
    query = select(Job)
    if status is not None:
        query = query.where(Job.status == status)
    if panel_id is not None:
        query = query.where(Job.panel_id == panel_id)
    count = session.scalar(select(func.count()).select_from(query.subquery()))
    rows = session.scalars(query.order_by(Job.id.desc()).offset(skip).limit(limit)).all()
    return list(rows), int(count)


def _claimable(now):
    return or_(Job.status == "queued", and_(Job.status == "running", Job.lease_until < now))


def claim_jobs(db: Database, *, worker_id: str, limit: int, lease_s: float,
               max_attempts: int) -> tuple[list[tuple[Job, Panel]], list[Job]]:
    """Claim up to `limit` queued jobs, or running jobs whose lease ran out (their worker died).

    Returns ``(claimed, given_up)``: claimed jobs with their panels, and jobs that had already been
    interrupted `max_attempts` times, now failed. Rows are locked while claimed (``FOR UPDATE SKIP
    LOCKED`` on PostgreSQL; SQLite's write lock), so two workers never claim one job.
    """
    now = utcnow()
    with db.read() as session:  # a cheap look first: no write lock while the queue is empty
        if session.scalar(select(Job.id).where(_claimable(now)).limit(1)) is None:
            return [], []
    with db.write() as session:
        jobs = session.scalars(select(Job).where(_claimable(now)).order_by(Job.id).limit(limit)
                               .with_for_update(skip_locked=True, of=Job)).all()
        claimed, given_up = [], []
        for job in jobs:
            if job.attempts >= max_attempts:
                job.status, job.finished_at, job.lease_until = "failed", now, None
                job.error = f"gave up after {job.attempts} interrupted attempts"
                given_up.append(job)
                continue
            job.status, job.worker_id, job.attempts = "running", worker_id, job.attempts + 1
            job.lease_until, job.started_at = now + timedelta(seconds=lease_s), now
            claimed.append((job, session.get(Panel, job.panel_id)))
        return claimed, given_up


def renew_leases(db: Database, *, worker_id: str, job_ids, lease_s: float) -> None:
    if not job_ids:
        return
    until = utcnow() + timedelta(seconds=lease_s)
    with db.write() as session:
        for job in session.scalars(select(Job).where(Job.id.in_(list(job_ids)), Job.worker_id == worker_id,
                                                     Job.status == "running")):
            job.lease_until = until


def _owned(session, job_id: int, worker_id: str) -> Job | None:
    job = session.get(Job, job_id)
    if job is None or job.status != "running" or job.worker_id != worker_id:
        return None  # the lease ran out and another worker took the job over
    return job


def finish_job(db: Database, *, job_id: int, worker_id: str, result: dict, decision: Decision) -> bool:
    """Record a finished job's result and decision; False when this worker no longer owns it."""
    with db.write() as session:
        job = _owned(session, job_id, worker_id)
        if job is None:
            return False
        job.status, job.finished_at, job.lease_until = "succeeded", utcnow(), None
        job.result, job.passed, job.decision, job.error = result, decision.passed, decision.model_dump(), None
        return True


def fail_job(db: Database, *, job_id: int, worker_id: str, error: str) -> bool:
    with db.write() as session:
        job = _owned(session, job_id, worker_id)
        if job is None:
            return False
        job.status, job.finished_at, job.lease_until, job.error = "failed", utcnow(), None, error
        return True


def release_jobs(db: Database, *, worker_id: str, job_ids, refund: bool) -> None:
    """Put this worker's running jobs back in the queue (on shutdown, with `refund` of the attempt)."""
    if not job_ids:
        return
    with db.write() as session:
        for job_id in job_ids:
            job = _owned(session, job_id, worker_id)
            if job is not None:
                job.status, job.worker_id, job.lease_until = "queued", None, None
                job.attempts -= int(refund)


# --------------------------------------------------------------------------------------------
# Yield
# --------------------------------------------------------------------------------------------


def lot_yields(session, *, lot=None, skip=0, limit=100) -> tuple[list[dict], int]:
    """Yield per lot over each serial's newest revision: ISO-only and after correction.

    A panel passes on ISO when its class is within the accepting policy's class (decided when
    it was registered); it passes after correction when it passes on ISO or its newest
    finished correction passed. An ISO failure with no finished correction yet is pending.

    Returns
    -------
    (list of dict, int)
        Per lot: ``lot``, ``panels``, ``iso_pass``, ``corrected_pass``, ``corrected_fail``,
        ``pending``, ``iso_yield``, ``corrected_yield`` (fractions, None for an empty lot) and
        ``by_class``; and the number of lots in all.
    """
    latest = _latest_revisions()
    decided = (select(Job.panel_id, func.max(Job.id).label("job_id"))
               .where(Job.status == "succeeded").group_by(Job.panel_id).subquery())
    base = (select(Panel.lot, Panel.iso_class, Panel.iso_pass, Job.passed, decided.c.job_id)
            .join(latest, and_(Panel.serial == latest.c.serial, Panel.revision == latest.c.revision))
            .outerjoin(decided, decided.c.panel_id == Panel.id)
            .outerjoin(Job, Job.id == decided.c.job_id))
    if lot is not None:
        base = base.where(Panel.lot == lot)
    rows = base.subquery()

    def total(condition):
        return func.coalesce(func.sum(case((condition, 1), else_=0)), 0)

    summary = (select(rows.c.lot, func.count().label("panels"),
                      total(rows.c.iso_pass.is_(True)).label("iso_pass"),
                      total(or_(rows.c.iso_pass.is_(True), rows.c.passed.is_(True))).label("corrected_pass"),
                      total(and_(rows.c.iso_pass.is_(False), rows.c.job_id.is_(None))).label("pending"))
               .group_by(rows.c.lot))
    count = session.scalar(select(func.count()).select_from(summary.subquery()))
    page = session.execute(summary.order_by(rows.c.lot).offset(skip).limit(limit)).all()
    lots = [r.lot for r in page]
    by_class = {name: {} for name in lots}
    if lots:
        for r in session.execute(select(rows.c.lot, rows.c.iso_class, func.count())
                                 .where(rows.c.lot.in_(lots)).group_by(rows.c.lot, rows.c.iso_class)):
            by_class[r[0]][r[1]] = int(r[2])
    out = []
    for r in page:
        panels, iso, corrected, pending = int(r.panels), int(r.iso_pass), int(r.corrected_pass), int(r.pending)
        out.append({
            "lot": r.lot, "panels": panels, "iso_pass": iso, "corrected_pass": corrected,
            "corrected_fail": panels - corrected - pending, "pending": pending,
            "iso_yield": iso / panels if panels else None,
            "corrected_yield": corrected / panels if panels else None,
            "by_class": by_class[r.lot],
        })
    return out, int(count)
