"""Models shipped with paampc (registered at start-up, read-only) beside those trainings made.

Revision ID: 0009
Revises: 0008
"""

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("models") as batch:
        batch.alter_column("training_id", existing_type=sa.String(32), nullable=True)
        batch.alter_column("dataset_id", existing_type=sa.String(32), nullable=True)
        batch.add_column(sa.Column("shipped", sa.Boolean(), nullable=False, server_default=sa.false()))


def downgrade() -> None:
    with op.batch_alter_table("models") as batch:
        batch.drop_column("shipped")
        batch.alter_column("dataset_id", existing_type=sa.String(32), nullable=False)
        batch.alter_column("training_id", existing_type=sa.String(32), nullable=False)
