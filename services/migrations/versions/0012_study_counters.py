"""A study's state kept with it: a version against lost updates between serve processes, and
its trial counts and best trial, so that ask, tell and the study list read no trial table scan.

Revision ID: 0012
Revises: 0011
"""

import sqlalchemy as sa
from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None

COUNTERS = ("version", "n_trials", "n_told", "n_failed", "n_abandoned")


def upgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        for name in COUNTERS:
            batch.add_column(sa.Column(name, sa.Integer(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("best_number", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("best_reward", sa.Float(), nullable=True))
    # the studies so far: counts from their trials; the best is the first trial of highest reward
    op.execute(
        """
        UPDATE studies SET
          version = 1,
          n_trials = (SELECT COUNT(*) FROM trials t WHERE t.study_id = studies.id),
          n_told = (SELECT COUNT(*) FROM trials t WHERE t.study_id = studies.id
                    AND t.status IN ('completed', 'failed')),
          n_failed = (SELECT COUNT(*) FROM trials t WHERE t.study_id = studies.id AND t.status = 'failed'),
          n_abandoned = (SELECT COUNT(*) FROM trials t WHERE t.study_id = studies.id AND t.status = 'abandoned'),
          best_reward = (SELECT MAX(t.reward) FROM trials t WHERE t.study_id = studies.id
                         AND t.status IN ('completed', 'failed'))
        """
    )
    op.execute(
        """
        UPDATE studies SET best_number = (
          SELECT MIN(t.number) FROM trials t WHERE t.study_id = studies.id
          AND t.status IN ('completed', 'failed') AND t.reward = studies.best_reward)
        """
    )


def downgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        for name in (*COUNTERS, "best_number", "best_reward"):
            batch.drop_column(name)
