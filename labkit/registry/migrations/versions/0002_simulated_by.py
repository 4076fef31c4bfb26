"""calibration.simulated_by: what marked a session simulated

A session is simulated when its run started labkit's simulators or an instrument that answered
declared itself one (labkit.core.simulated). The column keeps which, as JSON {instrument:
identity text}; NULL on rows registered before it existed, whose `simulated` came from the
run's own flag alone.

Revision ID: 0002
Revises: 0001
Create Date: 2027-01-10
"""
from alembic import op
import sqlalchemy as sa

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("calibration") as batch:
        batch.add_column(sa.Column("simulated_by", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("calibration") as batch:
        batch.drop_column("simulated_by")
