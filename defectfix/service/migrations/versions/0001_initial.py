"""Initial schema: policies, panels (revisions of a serial), jobs.

Revision ID: 0001
Revises:
Create Date: 2025-01-01
"""

import sqlalchemy as sa
from alembic import op

from defectfix.service.models import UTCDateTime

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "policies",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("digest", sa.String(64), nullable=False),
        sa.Column("rule", sa.JSON(), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.UniqueConstraint("digest", name="uq_policies_digest"),
    )
    op.create_table(
        "panels",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("serial", sa.String(64), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("lot", sa.String(64), nullable=False),
        sa.Column("geometry", sa.String(64), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("map_digest", sa.String(64), nullable=False),
        sa.Column("defect_map", sa.Text(), nullable=False),
        sa.Column("iso_class", sa.String(16), nullable=False),
        sa.Column("classification", sa.JSON(), nullable=False),
        sa.Column("iso_pass", sa.Boolean(), nullable=False),
        sa.Column("iso_policy_id", sa.Integer(), sa.ForeignKey("policies.id"), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.UniqueConstraint("serial", "revision", name="uq_panels_serial_revision"),
        sa.UniqueConstraint("serial", "map_digest", name="uq_panels_serial_map"),
    )
    op.create_index("ix_panels_serial", "panels", ["serial"])
    op.create_index("ix_panels_lot", "panels", ["lot"])
    op.create_index("ix_panels_iso_class", "panels", ["iso_class"])
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("panel_id", sa.Integer(), sa.ForeignKey("panels.id"), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("policy_id", sa.Integer(), sa.ForeignKey("policies.id"), nullable=False),
        sa.Column("worker_id", sa.String(64), nullable=True),
        sa.Column("lease_until", UTCDateTime(), nullable=True),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("started_at", UTCDateTime(), nullable=True),
        sa.Column("finished_at", UTCDateTime(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("passed", sa.Boolean(), nullable=True),
        sa.Column("decision", sa.JSON(), nullable=True),
    )
    op.create_index("ix_jobs_panel_id", "jobs", ["panel_id"])
    op.create_index("ix_jobs_status", "jobs", ["status"])
    op.create_index("ix_jobs_lease_until", "jobs", ["lease_until"])


def downgrade() -> None:
    op.drop_table("jobs")
    op.drop_table("panels")
    op.drop_table("policies")
