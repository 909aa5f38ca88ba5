"""Fanning one job out over many workers: chunk rows claimed from the database.

A fanned-out job's parent task plans the work (pseudo_label: the label set, theta and the
frames of ``D^u``; evaluate: the models and the validation frames' ground truth; export:
every frame's archive entry and the manifest), writes one :class:`~app.db.tables.JobChunk`
row per ``CONCORD_CHUNK_FRAMES`` frames (or the job's ``chunk_frames``) and the plan
(``jobs.plan``) in one transaction and sends one message per chunk; then it returns
without finishing the job (:class:`JobDeferredError`). Any worker on the job's queue takes
a chunk. A job type fans out through one :class:`ChunkKind`: a plain chunk body and a
finaliser in :mod:`app.loop.job_bodies`; the machinery here is the same for every kind.

Why rows and not a Celery chord: the database stays the one source of truth. A chord's
state lives in the result backend (the service runs without one) and a chord whose
header task is lost with its worker never fires; a chunk row is claimed, heartbeaten and
owned exactly like a job (:mod:`app.loop.jobs`), so the reconciler finds a chunk lost with
its worker by its stale heartbeat and re-sends it, and a duplicate message is dropped at
claim time. Celery still carries the messages (one task per chunk, ``send_task``).

* claim: ``queued -> running`` and ``attempts + 1`` (the owner's token), only while the
  job is ``running``, so cancelling the job stops every chunk that has not started;
* every write of a chunk is conditional on its token *and* the job still running, so a
  started chunk stops at its next progress report after a cancel or a take-over;
* progress: the chunk's ``done``; the job's progress and ETA are the sum over its chunks;
* the finaliser runs exactly once: the conditional ``UPDATE jobs SET status='succeeded'
  WHERE status='running' AND <no unfinished chunk>`` is done in the same transaction as
  the finaliser's writes, so of two chunks finishing together only one wins (the other's
  UPDATE waits on the row lock, then matches nothing); what a kind prepares before (an
  export's archive) is made with no row locked, so a cancel need not wait for it;
* a chunk's permanent failure fails the job (in the same transaction); the other chunks
  stop at their next report.

Chunks are idempotent: they write frames through the same upserts as an unfanned job.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NoReturn

from sqlalchemy import exists, func, select, update
from sqlalchemy.orm import Session

from app.db.session import session_scope
from app.db.tables import Job, JobChunk, utcnow
from app.enums import JobStatus
from app.loop.enqueue import Sender, try_send_chunk
from app.loop.jobs import (
    PROGRESS_MIN_INTERVAL_S,
    TAKEOVER_HEARTBEATS,
    TRANSIENT_ERRORS,
    JobContext,
    JobDeferredError,
    JobInfo,
    JobStoppedError,
    Outcome,
    _heartbeat,
)
from app.settings import Settings

log = logging.getLogger("concord.worker")

# (settings, job, chunk results in chunk order) -> what the finaliser needs that takes long
# to make (an export's archive), made before the job's row is locked
Prepare = Callable[[Settings, JobInfo, list[dict[str, Any]]], dict[str, Any]]
# (session, job, chunk results in chunk order, settings, what Prepare made or {}) -> the
# job's result
Finaliser = Callable[
    [Session, JobInfo, list[dict[str, Any]], Settings, dict[str, Any]], dict[str, Any]
]
# (settings, chunk results) -> None, run once the finaliser committed (scratch removal)
AfterFinalise = Callable[[Settings, list[dict[str, Any]]], None]


def split_chunks(items: Sequence[int], size: int) -> list[list[int]]:
    """``items`` in order, in slices of at most ``size`` (>= 1)."""
    n = max(1, int(size))
    return [list(items[i : i + n]) for i in range(0, len(items), n)]


# frame ids of one chunk -> that chunk's part of the plan (JSON)
ChunkPlanner = Callable[[list[int]], dict[str, Any]]


def create_chunks(
    db: Session, job_id: int, frame_ids: Sequence[int], size: int,
    plan: dict[str, Any] | None = None, chunk_plan: ChunkPlanner | None = None,
) -> list[int]:  # fmt: skip
    """The job's chunk rows (created once: a re-run keeps the existing ones, and the plan
    they were made with), each with ``chunk_plan(its frame ids)``, and ``plan`` into the
    job row; the ids of chunks still to do, in order. Not committed."""
    rows = db.scalars(select(JobChunk).where(JobChunk.job_id == job_id)).all()
    if not rows:
        now = utcnow()
        rows = [
            JobChunk(
                job_id=job_id,
                index=i,
                frame_ids=part,
                status=JobStatus.QUEUED.value,
                total=len(part),
                heartbeat_at=now,
                plan=chunk_plan(part) if chunk_plan is not None else None,
            )
            for i, part in enumerate(split_chunks(frame_ids, size))
        ]
        db.add_all(rows)
        if plan is not None:
            db.execute(update(Job).where(Job.id == job_id).values(plan=plan))
        db.flush()
    todo = [r for r in rows if r.status in (JobStatus.QUEUED, JobStatus.RUNNING)]
    return [int(r.id) for r in sorted(todo, key=lambda r: r.index)]


def chunk_size(job: JobInfo, settings: Settings) -> int:
    """Frames per chunk: the job's ``chunk_frames`` param, else ``CONCORD_CHUNK_FRAMES``."""
    return max(1, int(job.params.get("chunk_frames") or settings.chunk_frames))


def job_plan(db: Session, job_id: int) -> dict[str, Any]:
    """The plan :func:`fan_out` stored with the job's chunks (``{}`` when none)."""
    return dict(db.scalar(select(Job.plan).where(Job.id == job_id)) or {})


def chunk_plans(db: Session, job_id: int) -> list[dict[str, Any]]:
    """Every chunk's part of the plan, in chunk order (for a finaliser)."""
    q = select(JobChunk.plan).where(JobChunk.job_id == job_id).order_by(JobChunk.index)
    return [dict(p or {}) for p in db.scalars(q).all()]


def fan_out(
    ctx: JobContext,
    frame_ids: Sequence[int],
    sender: Sender | None = None,
    plan: dict[str, Any] | None = None,
    chunk_plan: ChunkPlanner | None = None,
) -> NoReturn:
    """Write the job's chunk rows of :func:`chunk_size` frames and the plan in one
    transaction, send one message per chunk and end the parent task
    (:class:`JobDeferredError`). The plan is JSON: ``plan`` what every chunk and the
    finaliser read (:func:`job_plan`), ``chunk_plan(frame ids)`` a chunk's own part
    (``ctx.chunk.plan``; all of them: :func:`chunk_plans`), so a chunk never reads every
    frame's. A message that fails to send leaves its row ``queued`` for the reconciler."""
    ctx.check()
    with ctx.session() as db:
        size = chunk_size(ctx.job, ctx.settings)
        ids = create_chunks(db, ctx.job.id, frame_ids, size, plan, chunk_plan)
        prog = job_progress(db, ctx.job.id, ctx.job.type, utcnow())
        db.execute(
            update(Job)
            .where(Job.id == ctx.job.id, Job.status == JobStatus.RUNNING)
            .where(Job.attempts == ctx.job.attempt)
            .values(progress=prog, heartbeat_at=utcnow())
        )
    for cid in ids:
        try_send_chunk(cid, ctx.job.type, sender, ctx.settings)
    ctx.log.info("job %s: %d chunks of %d frames sent", ctx.job.id, len(ids), len(frame_ids))
    raise JobDeferredError(f"job {ctx.job.id} continues in {len(ids)} chunks")


def job_progress(db: Session, job_id: int, stage: str, now: dt.datetime) -> dict[str, Any]:
    """The job's progress as the sum of its chunks': ``done``/``total`` frames, chunks
    finished, and an ETA from the frames done since the first chunk started."""
    done, total, first, n, finished = db.execute(
        select(
            func.coalesce(func.sum(JobChunk.done), 0),
            func.coalesce(func.sum(JobChunk.total), 0),
            func.min(JobChunk.started_at),
            func.count(),
            func.count().filter(JobChunk.status == JobStatus.SUCCEEDED),
        ).where(JobChunk.job_id == job_id)
    ).one()
    eta = None
    if first is not None and done:
        if first.tzinfo is None:  # SQLite drops the zone of an aggregate
            first = first.replace(tzinfo=dt.UTC)
        elapsed = (now - first).total_seconds()
        eta = elapsed / done * (total - done)
    return {
        "stage": stage,
        "done": int(done),
        "total": int(total),
        "eta_s": eta,
        "chunks": int(n),
        "chunks_done": int(finished),
    }


@dataclass(frozen=True)
class ChunkInfo:
    """The chunk row as its task sees it when it starts."""

    id: int
    index: int
    frame_ids: list[int]
    attempt: int
    worker: str
    plan: dict[str, Any] = field(default_factory=dict)  # its part of the job's plan


class ChunkContext(JobContext):
    """A :class:`JobContext` whose ownership, heartbeat and progress are the chunk's."""

    chunk: ChunkInfo

    def _owned(self, values: dict[str, Any]) -> bool:
        running_job = select(Job.id).where(Job.id == self.job.id, Job.status == JobStatus.RUNNING)
        with self.session() as s:
            res = s.execute(
                update(JobChunk)
                .where(JobChunk.id == self.chunk.id, JobChunk.status == JobStatus.RUNNING)
                .where(JobChunk.attempts == self.chunk.attempt, JobChunk.job_id.in_(running_job))
                .values(**values)
            )
            return bool(getattr(res, "rowcount", 0))

    def progress(self, stage: str, done: int, total: int, **extra: Any) -> None:
        """The chunk's ``done`` frames, and the job's progress summed over its chunks."""
        self.check()
        now = time.monotonic()
        if done < total and now - self._last_write < PROGRESS_MIN_INTERVAL_S:
            return
        self._last_write = now
        if not self._owned({"done": done, "heartbeat_at": utcnow()}):
            self._stopped.set()
            self.check()
        self.sum_progress(stage)

    def plan(self) -> dict[str, Any]:
        """The job's plan, as the parent stored it with the chunks (:func:`job_plan`)."""
        with self.session() as s:
            return job_plan(s, self.job.id)

    def sum_progress(self, stage: str) -> None:
        """Write the job's progress: the sum over its chunks."""
        with self.session() as s:
            prog = job_progress(s, self.job.id, stage, utcnow())
            s.execute(
                update(Job)
                .where(Job.id == self.job.id, Job.status == JobStatus.RUNNING)
                .values(progress=prog, heartbeat_at=utcnow())
            )


@dataclass(frozen=True)
class ChunkKind:
    """A fanned-out job type: the body of one chunk, the finaliser of the job, what to make
    before the finaliser locks the job (``prepare``: blobs that take long to write, so that
    a cancel meanwhile need not wait) and what to do once the finaliser committed
    (``after``: e.g. remove the chunks' scratch blobs)."""

    body: Callable[[ChunkContext], dict[str, Any]]
    finish: Finaliser
    after: AfterFinalise | None = None
    prepare: Prepare | None = None


def claim_chunk(chunk_id: int, settings: Settings, worker: str) -> tuple[JobInfo, ChunkInfo] | None:
    """Move a queued chunk of a running job to running, or take over a running chunk whose
    owner stopped beating (a message re-delivered after its pool child was killed);
    ``None`` when there is nothing to do (a duplicate message for a live owner, a finished
    chunk, a cancelled or finished job).

    As :func:`app.loop.jobs.claim`: a running chunk is taken over once it has been silent
    for :data:`TAKEOVER_HEARTBEATS` heartbeat intervals (waiting at most that long), and the
    message is dropped as soon as a newer heartbeat shows its owner alive. The chunk row is
    locked for the check and the claim; the new attempt number makes the old owner's
    writes match nothing.
    """
    silence = TAKEOVER_HEARTBEATS * settings.heartbeat_interval_s
    first_beat: dt.datetime | None = None
    while True:
        with session_scope(settings.database_url) as s:
            ch = s.get(JobChunk, chunk_id, with_for_update=True)
            if ch is None or ch.status not in (JobStatus.QUEUED, JobStatus.RUNNING):
                return None
            job = s.get(Job, ch.job_id)
            if job is None or job.status != JobStatus.RUNNING:
                if ch.status == JobStatus.QUEUED:
                    ch.status = JobStatus.CANCELLED.value
                    ch.finished_at = utcnow()
                return None
            now = utcnow()
            beat = ch.heartbeat_at or ch.started_at or now
            silent = (now - beat).total_seconds()
            if ch.status == JobStatus.QUEUED or silent > silence:
                if ch.status == JobStatus.RUNNING:
                    log.warning(
                        "job %s chunk %s: no heartbeat for %.1fs; attempt %s takes it over",
                        job.id, ch.index, silent, ch.attempts + 1,
                    )  # fmt: skip
                ch.status = JobStatus.RUNNING.value
                ch.attempts += 1
                ch.worker = worker
                ch.done = 0  # a re-run counts its frames again
                ch.started_at = ch.started_at or now
                ch.heartbeat_at = now
                ch.error = None
                info = JobInfo(
                    job.id, job.project_id, job.type, dict(job.params or {}), job.attempts
                )
                frames = [int(f) for f in ch.frame_ids]
                chunk = ChunkInfo(ch.id, ch.index, frames, ch.attempts, worker, dict(ch.plan or {}))
                return info, chunk
        if first_beat is None:
            first_beat = beat
        elif beat != first_beat:
            return None  # the owner beat since this message arrived: it is alive
        time.sleep(min(max(silence - silent, 0.0) + 0.05, silence))


def finalise(job_id: int, settings: Settings, kind: ChunkKind) -> bool:
    """Finish the job once every chunk succeeded: ``kind.finish``'s writes and the job's
    ``succeeded`` commit together, exactly once; then ``kind.after`` (not transactional: a
    finaliser whose worker dies between the commit and ``after`` leaves its scratch).
    ``False`` when not (yet) this caller's.

    ``kind.prepare`` runs first, with no row locked: a cancel while it runs wins, and the
    finaliser then matches nothing. What it wrote is content-addressed, so two finalisers
    racing write the same blob; a cancelled job's is an orphan that ``concord admin check
    --repair`` removes."""
    unfinished = exists().where(JobChunk.job_id == job_id, JobChunk.status != JobStatus.SUCCEEDED)
    with session_scope(settings.database_url) as s:
        job = s.get(Job, job_id)
        if job is None or job.status != JobStatus.RUNNING or s.scalar(select(unfinished)):
            return False
        info = JobInfo(job.id, job.project_id, job.type, dict(job.params or {}), job.attempts)
        results = s.scalars(
            select(JobChunk.result).where(JobChunk.job_id == job_id).order_by(JobChunk.index)
        ).all()
        # every chunk succeeded: their results no longer change
        chunks = [dict(r or {}) for r in results]
    prepared = kind.prepare(settings, info, chunks) if kind.prepare else {}
    with session_scope(settings.database_url) as s:
        # The conditional UPDATE first: its row lock makes a concurrent finaliser wait and
        # then match nothing, so the finaliser's writes below happen once.
        won = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == JobStatus.RUNNING, ~unfinished)
            .values(status=JobStatus.SUCCEEDED.value, finished_at=utcnow())
        )
        if not getattr(won, "rowcount", 0):
            return False
        result = kind.finish(s, info, chunks, settings, prepared)
        prog = {**job_progress(s, job_id, "done", utcnow()), "eta_s": 0.0}
        s.execute(update(Job).where(Job.id == job_id).values(result=result, progress=prog))
    log.info("job %s finalised: job %s succeeded", job_id, job_id)
    if kind.after is not None:
        kind.after(settings, chunks)
    return True


def _fail_job(ctx: ChunkContext, error: str) -> None:
    """The chunk and its job fail together (the other chunks stop at their next report)."""
    with ctx.session() as s:
        s.execute(
            update(JobChunk)
            .where(JobChunk.id == ctx.chunk.id, JobChunk.attempts == ctx.chunk.attempt)
            .values(status=JobStatus.FAILED.value, error=error, finished_at=utcnow())
        )
        s.execute(
            update(Job)
            .where(Job.id == ctx.job.id, Job.status == JobStatus.RUNNING)
            .values(
                status=JobStatus.FAILED.value,
                error=f"chunk {ctx.chunk.index}: {error}",
                finished_at=utcnow(),
            )
        )


def run_chunk(
    chunk_id: int,
    kind: ChunkKind,
    settings: Settings,
    retry_later: Callable[[int, float], None],
    worker: str = "",
    time_limit_errors: tuple[type[BaseException], ...] = (),
) -> Outcome:
    """Claim chunk ``chunk_id``, run ``kind.body`` with heartbeats, record its result and,
    when it was the last chunk, :func:`finalise` the job. A transient error puts the chunk
    back to ``queued`` and calls ``retry_later(chunk_id, delay)``."""
    claimed = claim_chunk(int(chunk_id), settings, worker)
    if claimed is None:
        log.info("chunk %s: not queued or its job not running; skipping", chunk_id)
        return Outcome("skipped")
    info, chunk = claimed
    adapter = logging.LoggerAdapter(log, {"job_id": info.id})
    ctx = ChunkContext(job=info, settings=settings, log=adapter)
    ctx.chunk = chunk
    adapter.info("job %s chunk %s attempt %s started", info.id, chunk.index, chunk.attempt)
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(ctx, stop), daemon=True)
    beat.start()
    try:
        result = kind.body(ctx)
        ctx.check()
        done = {
            "status": JobStatus.SUCCEEDED.value,
            "done": len(chunk.frame_ids),
            "result": result,
            "finished_at": utcnow(),
        }
        if not ctx._owned(done):
            raise JobStoppedError(f"chunk {chunk.id} no longer owned")
        ctx.sum_progress(info.type)
    except JobStoppedError:
        adapter.info("job %s chunk %s stopped", info.id, chunk.index)
        return Outcome("stopped", info)
    except TRANSIENT_ERRORS as exc:
        if chunk.attempt > settings.task_max_retries:
            _fail_job(ctx, f"transient error, retries exhausted: {exc}")
            return Outcome("failed", info)
        delay = settings.task_retry_backoff_s * 2 ** (chunk.attempt - 1)
        ctx._owned({"status": JobStatus.QUEUED.value, "heartbeat_at": utcnow()})
        retry_later(chunk.id, delay)
        return Outcome("retry", info)
    except time_limit_errors:
        _fail_job(ctx, "time limit exceeded (CONCORD_TASK_SOFT_TIME_LIMIT_S)")
        return Outcome("failed", info)
    except Exception as exc:
        adapter.error("job %s chunk %s failed: %s\n%s", info.id, chunk.index, exc,
                      traceback.format_exc())  # fmt: skip
        _fail_job(ctx, f"{type(exc).__name__}: {exc}")
        return Outcome("failed", info)
    finally:
        stop.set()
        beat.join(timeout=5)
    finalise(info.id, settings, kind)
    return Outcome("succeeded", info)
