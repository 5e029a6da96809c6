"""the rows that grow with agents x timesteps, compressed

The iterations' ``analysis``, ``cp``, ``constraints`` and ``next_constraints``, the jobs' ``final_plans``,
``final_conflicts``, ``repair`` and ``final_analysis``, and the planner calls' ``prompt`` and ``response`` become
zlib-compressed bytes (BLOB, BYTEA) in the forms of ``app.service.compressed``: the analyses member by member,
the rest whole. A JSON null becomes SQL NULL. The downgrade writes every value back as JSON (or plain) text.

Revision ID: 0011
Revises: 0010
"""

import json

import orjson
import sqlalchemy as sa
from alembic import op

from app.service.compressed import decode_text, encode_json, encode_text, json_bytes

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

ANALYSIS, JSON, TEXT = "analysis", "json", "text"  # a JSON object stored by member, JSON stored whole, text
# by table: its key, the rows rewritten at a time (an analysis of 10,000 agents is tens of MB as text), the columns
COLUMNS = {
    "iterations": ("id", 10, {"analysis": ANALYSIS, "cp": JSON, "constraints": JSON, "next_constraints": JSON}),
    "jobs": ("id", 10, {"final_plans": JSON, "final_conflicts": JSON, "repair": JSON, "final_analysis": ANALYSIS}),
    "planner_calls": ("id", 1000, {"prompt": TEXT, "response": TEXT}),
}


def _type_before(kind: str) -> sa.types.TypeEngine:
    return sa.Text() if kind == TEXT else sa.JSON()


def _json(text: bytes):
    try:
        return orjson.loads(text)
    except orjson.JSONDecodeError:  # NaN and Infinity, which the JSON columns' writer wrote and orjson refuses
        return json.loads(text)


def _compressed(kind: str, text: bytes) -> bytes | None:
    if kind == TEXT:
        return encode_text(text.decode())
    value = _json(text)
    return None if value is None else encode_json(value, by_member=kind == ANALYSIS)


def _plain(kind: str, blob: bytes) -> str:
    return decode_text(blob) if kind == TEXT else json_bytes(blob).decode()


def _rewrite(table: str, rewrite) -> None:
    """Every row's columns of ``table`` through ``rewrite(kind, value)`` (SQL NULL stays), in batches by key."""
    key, batch, columns = COLUMNS[table]
    connection = op.get_bind()
    select = sa.text(
        f"SELECT {key}, {', '.join(columns)} FROM {table} WHERE {key} > :last ORDER BY {key} LIMIT {batch}"
    )
    update = sa.text(f"UPDATE {table} SET {', '.join(f'{n} = :{n}' for n in columns)} WHERE {key} = :key")
    last: int | str = "" if table == "jobs" else 0
    while rows := connection.execute(select, {"last": last}).all():
        values = [
            {
                "key": row[0],
                **{n: None if v is None else rewrite(kind, v) for (n, kind), v in zip(columns.items(), row[1:])},
            }
            for row in rows
        ]
        connection.execute(update, values)
        last = rows[-1][0]


def upgrade() -> None:
    for table, (_, _, columns) in COLUMNS.items():
        with op.batch_alter_table(table) as batch:
            for name, kind in columns.items():  # the text as bytes (SQLite: CAST AS BLOB), compressed below
                batch.alter_column(
                    name,
                    type_=sa.LargeBinary(),
                    existing_type=_type_before(kind),
                    postgresql_using=f"convert_to({name}::text, 'UTF8')",
                )
        _rewrite(table, _compressed)


def downgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    for table, (_, _, columns) in COLUMNS.items():
        # SQLite keeps the text as text (its JSON functions do not read a BLOB); PostgreSQL converts the bytes
        _rewrite(table, _plain if sqlite else lambda kind, blob: _plain(kind, blob).encode())
        with op.batch_alter_table(table) as batch:
            for name, kind in columns.items():
                batch.alter_column(
                    name,
                    type_=_type_before(kind),
                    existing_type=sa.LargeBinary(),
                    postgresql_using=f"convert_from({name}, 'UTF8')" + ("" if kind == TEXT else "::json"),
                )
