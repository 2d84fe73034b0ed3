"""patients.personal_bound as Text where 0003 made it varchar(400)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18 11:30:00

0003 was changed in place (String(400) -> Text) after it had been applied: a database already at
0003 kept varchar(400), and PostgreSQL refused the binding of a long non-ASCII patient code ('value
too long for type character varying(400)'). A no-op where the column is Text already, and on
SQLite (it does not enforce a VARCHAR's length).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name == "sqlite":
        return
    col = {c["name"]: c for c in sa.inspect(bind).get_columns("patients")}["personal_bound"]
    if isinstance(col["type"], sa.String) and col["type"].length is not None:
        op.alter_column("patients", "personal_bound", type_=sa.Text(), existing_type=col["type"],
                        existing_nullable=True)


def downgrade() -> None:
    # Text holds every binding 0003's code writes: nothing to undo (narrowing it could refuse rows)
    pass
