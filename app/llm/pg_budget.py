"""The LLM request budget of the distributed shape: the same limits as :mod:`.budget` (at most
``max_in_flight`` requests at once, at most ``requests_per_minute`` started and ``tokens_per_minute`` tokens
spent by the requests started in any 60 seconds, a pause for everyone after a 429), held over every worker on
every host, with the state in PostgreSQL.

Each budget is named (one per LLM profile). A request in flight holds a row of ``llm_budget_slots`` (its
budget, a slot number below ``max_in_flight``, a lease): taking a slot is one ``INSERT ... ON CONFLICT DO
UPDATE ... WHERE lease_until < now()``, atomic whoever races for it, and a slot whose holder died is free again
once its lease (the request timeout plus a margin) has passed. The starts of the last minute are rows of
``llm_budget_starts`` (with their tokens: expected at the start, then what the answer reports), counted and
added under a transaction-scoped advisory lock on the budget's name; a pause is the ``until`` of
``llm_budget_pauses``. Waiting is polling with short sleeps. The tables are made when first used (``CREATE ...
IF NOT EXISTS`` under an advisory lock, as workers may start at once; unlogged: they hold seconds of state,
nothing to keep over a crash).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING

from app.llm.budget import MAX_PAUSE_SECONDS, WINDOW_SECONDS, Start

if TYPE_CHECKING:
    import psycopg

_POLL_FIRST, _POLL_MAX = 0.01, 0.2
LEASE_MARGIN_SECONDS = 30.0

_SCHEMA = """
CREATE UNLOGGED TABLE IF NOT EXISTS llm_budget_slots (
    budget text NOT NULL, slot integer NOT NULL, holder text NOT NULL, lease_until timestamptz NOT NULL,
    PRIMARY KEY (budget, slot));
CREATE UNLOGGED TABLE IF NOT EXISTS llm_budget_starts (budget text NOT NULL, started_at timestamptz NOT NULL);
ALTER TABLE llm_budget_starts
    ADD COLUMN IF NOT EXISTS holder text, ADD COLUMN IF NOT EXISTS tokens integer NOT NULL DEFAULT 0;
CREATE INDEX IF NOT EXISTS llm_budget_starts_budget ON llm_budget_starts (budget, started_at);
CREATE UNLOGGED TABLE IF NOT EXISTS llm_budget_pauses (budget text PRIMARY KEY, until timestamptz NOT NULL);
"""

_TAKE_SLOT = """
INSERT INTO llm_budget_slots (budget, slot, holder, lease_until)
SELECT %(budget)s, s, %(holder)s, now() + make_interval(secs => %(lease)s)
FROM generate_series(0, %(limit)s - 1) AS s
WHERE NOT EXISTS (SELECT 1 FROM llm_budget_slots t WHERE t.budget = %(budget)s AND t.slot = s AND t.lease_until > now())
ORDER BY s LIMIT 1
ON CONFLICT (budget, slot) DO UPDATE SET holder = excluded.holder, lease_until = excluded.lease_until
WHERE llm_budget_slots.lease_until <= now()
RETURNING slot
"""

_WAIT = """
WITH recent AS (SELECT started_at FROM llm_budget_starts
                WHERE budget = %(b)s AND started_at > now() - make_interval(secs => %(window)s)
                ORDER BY started_at DESC LIMIT %(rpm)s)
SELECT coalesce((SELECT extract(epoch FROM until - now()) FROM llm_budget_pauses WHERE budget = %(b)s), 0),
       CASE WHEN %(rpm)s > 0 AND (SELECT count(*) FROM recent) >= %(rpm)s
            THEN extract(epoch FROM (SELECT min(started_at) FROM recent) + make_interval(secs => %(window)s) - now())
            ELSE 0 END,
       coalesce((SELECT extract(epoch FROM max(started_at) + make_interval(secs => %(window)s) - now())
                 FROM (SELECT started_at, sum(tokens) OVER (ORDER BY started_at DESC) AS newer FROM llm_budget_starts
                       WHERE budget = %(b)s AND started_at > now() - make_interval(secs => %(window)s)) AS starts
                 WHERE %(tpm)s > 0 AND newer + %(tokens)s > %(tpm)s), 0)
"""
_FORGET_OLD_STARTS = (
    "DELETE FROM llm_budget_starts WHERE budget = %(b)s AND started_at <= now() - make_interval(secs => %(window)s)"
)
_RECORD_START = """
INSERT INTO llm_budget_starts (budget, started_at, holder, tokens)
VALUES (%(b)s, clock_timestamp(), %(holder)s, %(tokens)s)
"""
_CORRECT_START = "UPDATE llm_budget_starts SET tokens = %(used)s WHERE budget = %(b)s AND holder = %(holder)s"


class PostgresBudget:
    """One named budget in the PostgreSQL database at ``dsn`` (libpq form); ``lease_seconds`` is how long a
    slot stays held by a holder that never gives it back (a worker that died)."""

    def __init__(
        self,
        dsn: str,
        name: str,
        *,
        max_in_flight: int | None,
        requests_per_minute: int | None,
        tokens_per_minute: int | None = None,
        lease_seconds: float = 60.0 + LEASE_MARGIN_SECONDS,
    ):
        self.dsn = dsn
        self.name = name
        self.max_in_flight = max_in_flight
        self.requests_per_minute = requests_per_minute
        self.tokens_per_minute = tokens_per_minute
        self.lease_seconds = lease_seconds
        self._connection: psycopg.AsyncConnection | None = None
        self._lock = asyncio.Lock()  # one statement at a time on the connection
        self._pauses: set[asyncio.Task] = set()

    async def _connected(self) -> psycopg.AsyncConnection:
        if self._connection is None or self._connection.closed:
            import psycopg  # the postgres extra's driver: loaded only where a budget is held in PostgreSQL

            self._connection = await psycopg.AsyncConnection.connect(self.dsn, autocommit=True)
            async with self._connection.transaction():  # CREATE ... IF NOT EXISTS races with itself: one at a time
                await self._connection.execute("SELECT pg_advisory_xact_lock(hashtext('llm_budget_schema'))")
                await self._connection.execute(_SCHEMA)
        return self._connection

    async def _execute(self, sql: str, params: dict) -> list[tuple]:
        async with self._lock:
            cursor = await (await self._connected()).execute(sql, params)
            return await cursor.fetchall() if cursor.description else []

    async def aclose(self) -> None:
        for task in list(self._pauses):
            await task
        if self._connection is not None:
            await self._connection.close()

    @asynccontextmanager
    async def request(self, tokens: int = 0) -> AsyncIterator[Start]:
        """Hold one slot, then wait until the rates and any pause allow the start of a request of ``tokens``
        (expected); gives its :class:`~app.llm.budget.Start`, whose ``used`` corrects its tokens at the end."""
        holder = uuid.uuid4().hex
        slot = await self._take_slot(holder)
        start = None
        try:
            start = Start(time=await self._wait_for_start(holder, tokens), tokens=tokens)
            yield start
        finally:
            import psycopg  # loaded already: the slot or the start went through it

            with contextlib.suppress(psycopg.Error):  # the lease frees a slot otherwise
                await asyncio.shield(self._finish(slot, holder, start))

    async def _take_slot(self, holder: str) -> int | None:
        if self.max_in_flight is None:
            return None
        params = {"budget": self.name, "holder": holder, "lease": self.lease_seconds, "limit": self.max_in_flight}
        pause = _POLL_FIRST
        while True:
            rows = await self._execute(_TAKE_SLOT, params)
            if rows:
                return rows[0][0]
            await asyncio.sleep(pause)
            pause = min(_POLL_MAX, pause * 2)

    async def _finish(self, slot: int | None, holder: str, start: Start | None) -> None:
        """Free the slot, and count the start for the tokens its answer reported."""
        if slot is not None:
            await self._execute(
                "DELETE FROM llm_budget_slots WHERE budget = %(budget)s AND slot = %(slot)s AND holder = %(holder)s",
                {"budget": self.name, "slot": slot, "holder": holder},
            )
        if start is not None and start.used is not None and start.used != start.tokens and self._counts_starts:
            await self._execute(_CORRECT_START, {"b": self.name, "holder": holder, "used": start.used})

    @property
    def _counts_starts(self) -> bool:
        return self.requests_per_minute is not None or self.tokens_per_minute is not None

    async def _wait_for_start(self, holder: str, tokens: int) -> float:
        """Wait until the pause and the per-minute limits allow the start; give its time (``time.time()``)."""
        while True:
            wait = await self._try_start(self.requests_per_minute, holder=holder, tokens=tokens)
            if wait <= 0:
                return time.time()
            await asyncio.sleep(min(wait, 1.0))

    async def _try_start(self, rpm: int | None, *, holder: str = "", tokens: int = 0) -> float:
        """Record a start of a request of ``tokens`` and give 0, or give the seconds to wait (a pause, or a
        per-minute limit). The count and the insert of a start are one transaction under the budget's advisory
        lock."""
        params = self._params(rpm, holder=holder, tokens=tokens)
        counted = rpm is not None or self.tokens_per_minute is not None
        async with self._lock:
            connection = await self._connected()
            async with connection.transaction():
                if counted:
                    await connection.execute("SELECT pg_advisory_xact_lock(hashtext(%(b)s))", params)
                cursor = await connection.execute(_WAIT, params)
                paused, requests_limited, tokens_limited = await cursor.fetchone()
                wait = max(float(paused), float(requests_limited), float(tokens_limited))
                if wait <= 0 and counted:
                    await connection.execute(_FORGET_OLD_STARTS, params)
                    await connection.execute(_RECORD_START, params)
        return wait

    async def wait_for(self, tokens: int = 0) -> float:
        """Seconds until a request of ``tokens`` may start, as the pause and the per-minute limits stand now."""
        rows = await self._execute(_WAIT, self._params(self.requests_per_minute, holder="", tokens=tokens))
        return max(0.0, *(float(value) for value in rows[0]))

    def _params(self, rpm: int | None, *, holder: str, tokens: int) -> dict:
        return {
            "b": self.name,
            "window": WINDOW_SECONDS,
            "rpm": rpm or 0,
            "tpm": self.tokens_per_minute or 0,
            "tokens": tokens,
            "holder": holder,
        }

    def slow_down(self, seconds: float) -> None:
        """No request of this budget starts, on any worker, for ``seconds`` from now (a longer pause stays)."""
        seconds = min(max(seconds, 0.0), MAX_PAUSE_SECONDS)
        sql = """
        INSERT INTO llm_budget_pauses (budget, until) VALUES (%(b)s, now() + make_interval(secs => %(s)s))
        ON CONFLICT (budget) DO UPDATE SET until = greatest(llm_budget_pauses.until, excluded.until)
        """
        task = asyncio.get_running_loop().create_task(self._execute(sql, {"b": self.name, "s": seconds}))
        self._pauses.add(task)
        task.add_done_callback(self._pauses.discard)
