"""Task jobs that run a share of their episodes on given plants (JobSpec.focus_plants, focus_share):
a campaign's next round where its last model failed.

Revision ID: 0014
Revises: 0013
"""

import sqlalchemy as sa
from alembic import op

revision = "0014"
down_revision = "0013"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("focus_plants", sa.JSON(), nullable=False, server_default="[]"))
        batch.add_column(sa.Column("focus_share", sa.Float(), nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("focus_share")
        batch.drop_column("focus_plants")
