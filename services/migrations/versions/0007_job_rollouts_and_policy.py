"""Run length of closed-loop sampling and the model that drives policy sampling.

Revision ID: 0007
Revises: 0006
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("rollout_steps", sa.Integer(), nullable=False, server_default="40"))
        batch.add_column(sa.Column("policy_model", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("policy_model")
        batch.drop_column("rollout_steps")
