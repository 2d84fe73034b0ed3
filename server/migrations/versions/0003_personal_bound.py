"""patients.personal_bound: the record a patient's sealed personal fields are bound to

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-18 10:20:00

The existing rows get NULL (sealed with the pseudonymous id alone as associated data; still
readable): the server re-binds them when it starts (it needs the master key, which a migration
does not have).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("patients", schema=None) as batch_op:
        # Text: the binding's JSON has the code with its non-ASCII characters escaped (up to 6 per
        # character of a 100-character code); a String(400) refused such a patient on PostgreSQL
        batch_op.add_column(sa.Column("personal_bound", sa.Text(), nullable=True))


def downgrade() -> None:
    # The bound rows' associated data is not the pseudonymous id: the code before this revision
    # cannot open them. Downgrading is refused rather than leaving records no version can read.
    raise RuntimeError("0003 cannot be downgraded: records re-bound since cannot be read by the code before it")
