"""At most one active (queued or running) correction job per panel, enforced by the database.

A partial unique index on ``jobs(panel_id) WHERE status IN ('queued', 'running')`` (SQLite and
PostgreSQL both have partial indexes). Before this, concurrent requests on PostgreSQL could queue
several jobs for one panel; the upgrade keeps the oldest active job of each panel and marks the
others failed, naming the job they duplicated, so the index can be built on existing data.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

ACTIVE = "status IN ('queued', 'running')"


def upgrade() -> None:
    connection = op.get_bind()
    duplicates = connection.execute(sa.text(
        f"SELECT j.id, (SELECT MIN(k.id) FROM jobs k WHERE k.panel_id = j.panel_id AND k.{ACTIVE}) AS kept "
        f"FROM jobs j WHERE j.{ACTIVE} AND j.id > (SELECT MIN(k.id) FROM jobs k "
        f"WHERE k.panel_id = j.panel_id AND k.{ACTIVE})"
    )).all()
    for job_id, kept in duplicates:
        connection.execute(sa.text(
            "UPDATE jobs SET status = 'failed', lease_until = NULL, finished_at = CURRENT_TIMESTAMP, "
            "error = :error WHERE id = :id"), {"id": job_id, "error": f"duplicate of job {kept} (one active "
                                                                   "job per panel, migration 0002)"})
    op.create_index("uq_jobs_one_active_per_panel", "jobs", ["panel_id"], unique=True,
                    sqlite_where=sa.text(ACTIVE), postgresql_where=sa.text(ACTIVE))


def downgrade() -> None:
    op.drop_index("uq_jobs_one_active_per_panel", table_name="jobs")
