"""calibrations, their estimates, supersessions, reports

Revision ID: 0001
Revises:
Create Date: 2026-12-20
"""
from alembic import op
import sqlalchemy as sa

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "calibration",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("recorded_utc", sa.DateTime(timezone=True), nullable=False),
        sa.Column("unit_serial", sa.BigInteger(), nullable=True),
        sa.Column("unit_model", sa.String(64), nullable=True),
        sa.Column("mounting_id", sa.String(64), nullable=False),
        sa.Column("operator", sa.String(128), nullable=True),
        sa.Column("procedure_name", sa.String(128), nullable=True),
        sa.Column("procedure_sha256", sa.String(64), nullable=False),
        sa.Column("session_path", sa.Text(), nullable=False),
        sa.Column("session_sha256", sa.String(64), nullable=False),
        sa.Column("session_run_id", sa.String(255), nullable=False),
        sa.Column("session_start_utc", sa.DateTime(timezone=True), nullable=True),
        sa.Column("session_status", sa.String(32), nullable=False),
        sa.Column("session_labkit_version", sa.String(32), nullable=True),
        sa.Column("software_version", sa.String(32), nullable=False),
        sa.Column("test_type", sa.String(64), nullable=False),
        sa.Column("nominal_rate_hz", sa.Double(), nullable=True),
        sa.Column("simulated", sa.Boolean(), nullable=False),
        sa.Column("n_states", sa.Integer(), nullable=True),
        sa.Column("n_samples", sa.Integer(), nullable=True),
        sa.Column("duration_s", sa.Double(), nullable=True),
        sa.Column("convergence_time_s", sa.Double(), nullable=True),
        sa.Column("filter_config_json", sa.Text(), nullable=False),
        sa.Column("result_json", sa.Text(), nullable=False),
        sa.Column("result_sha256", sa.String(64), nullable=False),
    )
    op.create_index("ix_calibration_unit_serial", "calibration", ["unit_serial"])
    op.create_index("ix_calibration_session_run_id", "calibration", ["session_run_id"])
    op.create_index("ix_calibration_session_start_utc", "calibration", ["session_start_utc"])
    op.create_table(
        "estimate",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("calibration_id", sa.Integer(), sa.ForeignKey("calibration.id"), nullable=False),
        sa.Column("name", sa.String(96), nullable=False),
        sa.Column("quantity", sa.String(64), nullable=False),
        sa.Column("axis", sa.String(16), nullable=True),
        sa.Column("value", sa.Double(), nullable=True),
        sa.Column("sigma", sa.Double(), nullable=True),
        sa.Column("unit", sa.String(32), nullable=False),
        sa.UniqueConstraint("calibration_id", "name"),
    )
    op.create_index("ix_estimate_calibration_id", "estimate", ["calibration_id"])
    op.create_table(
        "supersession",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("superseded_id", sa.Integer(), sa.ForeignKey("calibration.id"), nullable=False,
                  unique=True),
        sa.Column("superseding_id", sa.Integer(), sa.ForeignKey("calibration.id"), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("recorded_utc", sa.DateTime(timezone=True), nullable=False),
        sa.Column("operator", sa.String(128), nullable=True),
        sa.CheckConstraint("superseded_id <> superseding_id", name="not_itself"),
    )
    op.create_index("ix_supersession_superseding_id", "supersession", ["superseding_id"])
    op.create_table(
        "report",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("built_utc", sa.DateTime(timezone=True), nullable=False),
        sa.Column("out_dir", sa.Text(), nullable=False),
        sa.Column("index_path", sa.Text(), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("software_version", sa.String(32), nullable=False),
    )
    op.create_table(
        "report_input",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("report_id", sa.Integer(), sa.ForeignKey("report.id"), nullable=False),
        sa.Column("session_path", sa.Text(), nullable=False),
        sa.Column("session_sha256", sa.String(64), nullable=True),
        sa.Column("calibration_id", sa.Integer(), sa.ForeignKey("calibration.id"), nullable=True),
    )
    op.create_index("ix_report_input_report_id", "report_input", ["report_id"])
    op.create_index("ix_report_input_calibration_id", "report_input", ["calibration_id"])


def downgrade() -> None:
    for name in ("report_input", "report", "supersession", "estimate", "calibration"):
        op.drop_table(name)
