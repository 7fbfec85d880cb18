"""Which robot runs a trial: an ask may be for several robots of one client (a batch).

Revision ID: 0010
Revises: 0009
"""

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("robot_id", sa.String(256), nullable=True))
    # every trial so far was asked by its robot (or told by hand by its client)
    op.execute("UPDATE trials SET robot_id = client_id")
    with op.batch_alter_table("trials") as batch:
        batch.alter_column("robot_id", existing_type=sa.String(256), nullable=False)


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("robot_id")
