"""Rounds of a training that follows a running synthesis job.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("trainings") as batch:
        batch.add_column(sa.Column("rounds", sa.Integer, nullable=False, server_default="0"))
        batch.add_column(sa.Column("shards_used", sa.Integer, nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("trainings") as batch:
        batch.drop_column("shards_used")
        batch.drop_column("rounds")
