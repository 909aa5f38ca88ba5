"""The one settings class, read from ``CONCORD_*`` environment variables.

Defaults give the embedded mode: SQLite, a filesystem broker and blob storage, all under
``CONCORD_DATA_DIR`` (``./concord-data``). Production sets a PostgreSQL URL and a Redis
broker; nothing else changes.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# The concordance defaults, one value for the CLI (``concord pseudo-label``) and a new
# project of the service. theta 0.9 is the method's published threshold: a kept point is
# one the teachers are confident and agree on, so a student trained on D^p learns few
# wrong labels; a lower theta trades precision for coverage and is better chosen per run
# from a precision target on validation frames (``target_precision``, models/theta_choice).
DEFAULT_LAMBDA = 0.1
DEFAULT_THETA = 0.9


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CONCORD_", env_file=None, extra="ignore")

    data_dir: Path = Field(Path("concord-data"), description="Root for embedded-mode state.")
    database_url: str = Field(
        "", description="SQLAlchemy URL; default sqlite:///<data_dir>/concord.db"
    )
    storage_dir: Path | None = Field(None, description="Blob directory; default <data_dir>/blobs")
    broker_url: str = Field(
        "", description="Celery broker; default filesystem broker in <data_dir>"
    )
    result_backend: str = Field(
        "", description="Celery result backend (unused by jobs: state is in the DB)"
    )

    # HTTP
    host: str = "127.0.0.1"
    port: int = 8000
    api_key_header: str = "X-API-Key"
    # uvicorn processes of `concord serve`: the API is CPU-bound under many reviewers (the
    # service bench: 2 processes gave 1.6x the claims/s of 1 on the same database)
    api_workers: int = Field(1, ge=1)
    max_upload_bytes: int = 2 * 1024**3
    # JSON request bodies (project settings, splits, job params); uploads have the above.
    max_json_bytes: int = Field(8 * 1024**2, ge=1024)
    max_expanded_bytes: int = 8 * 1024**3
    max_expansion_ratio: float = 50.0
    max_archive_members: int = 200_000

    # Worker
    torch_threads: int = 1
    device: Literal["auto", "cpu", "cuda"] = "auto"
    worker_concurrency: int = 1
    task_soft_time_limit_s: int = 6 * 3600
    task_hard_time_limit_s: int = 6 * 3600 + 300
    reconcile_interval_s: float = 30.0
    reconcile_stale_after_s: float = 120.0
    review_lease_s: int = 600
    # Worker: queues, heartbeats, retries, scheduling
    queue_training: str = "training"
    queue_inference: str = "inference"
    # Beat's reconcile and retrain-policy ticks: a queue of their own, so a busy training
    # or inference worker never delays finding lost jobs or starting a due retrain
    queue_control: str = "control"
    # GPU workers (``concord worker --queues gpu`` with CONCORD_DEVICE=cuda): which kinds of
    # work go to the gpu queue instead of their own. Producers (API, workers, beat) and
    # consumers must agree, so it is set for the whole deployment (docker-compose.yml).
    queue_gpu: str = "gpu"
    gpu_work: Literal["none", "inference", "training", "all"] = "none"
    heartbeat_interval_s: float = 10.0
    task_max_retries: int = 3
    task_retry_backoff_s: float = 5.0
    worker_prefetch: int = 1
    # Frames per chunk of a fanned-out job (pseudo-labeling): small enough that every
    # worker gets a share and a chunk lost with its worker costs little, large enough
    # that its fixed cost (claim, materialising its sequences) stays small beside the
    # inference (~0.5 s a frame of 120,000 points on one CPU thread).
    chunk_frames: int = Field(32, ge=1, description="Frames per chunk of a fanned-out job.")
    beat_schedule_file: Path | None = Field(
        None, description="Beat state; default <data_dir>/celerybeat-schedule"
    )
    retrain_check_interval_s: float = 60.0
    train_epochs: int = 10
    promotion_min_gain: float = 0.0
    review_rare_class_freq: float = 0.01
    demo_sequences: int = 3
    demo_frames: int = 20
    # Training budget. CPU trainings are step-limited, so a step budget keeps the
    # cost of a run fixed as D^l grows; None keeps ``train_epochs``.
    train_steps: int | None = Field(
        None, ge=1, description="Optimiser steps per training run (overrides train_epochs)."
    )
    train_lr: float = Field(1e-3, gt=0, description="Adam learning rate of worker trainings.")
    train_batch_size: int = Field(2, ge=1, description="Windows per step of worker trainings.")
    # `make demo` (bench/demo.py): sized to run the loop in well under 10 min on 2 cores
    # with models that visibly learn (bench/segmentation.py's scan size and lr).
    demo_beams: int = 16
    demo_columns: int = 256
    # Measured on the demo data (T_{-1:1}, 8 labeled frames, equal compute): batch 1 x 240
    # steps reached val mIoU 0.110 at lr 5e-3 and 0.135 at 1e-2; batch 2 x 120: 0.060.
    demo_train_steps: int = 320
    demo_train_lr: float = 1e-2
    demo_train_batch_size: int = 1
    demo_theta: float = 0.9
    demo_accept_agreement: float = Field(
        0.8, description="Stand-in reviewer accepts a frame whose kept points agree this much."
    )

    # The pseudo-label zip's members: "stored" or "deflate" (level 1). bench/service_speed
    # measures both on real-size label files: stored streams ~80x faster for ~3x the bytes
    # (confidences are float32 noise to deflate), so it is delivered sooner up to links far
    # faster than deflate's own few MB/s; deflate only helps over a slow link.
    export_compression: Literal["stored", "deflate"] = "stored"

    # Data validation: |R^T R - I| and |det R - 1| allowed in a rigid pose or Tr;
    # poses on disk carry ~7 significant digits, so 1e-3 only flags real scale/shear.
    pose_rigid_tol: float = Field(1e-3, gt=0)

    # Engine: pseudo-label defaults of the concordance rule, for the CLI and new projects
    concordance_lambda: float = Field(
        DEFAULT_LAMBDA, ge=0, description="Agreement bonus per other teacher."
    )
    concordance_theta: float = Field(
        DEFAULT_THETA, ge=0, le=1, description="Confidence below which a point is ignored."
    )

    log_level: str = "INFO"

    @model_validator(mode="after")
    def _derive_defaults(self) -> Settings:
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'concord.db').resolve()}"
        if self.storage_dir is None:
            self.storage_dir = self.data_dir / "blobs"
        if not self.broker_url:
            self.broker_url = "filesystem://"
        return self

    @property
    def blob_dir(self) -> Path:
        """Blob storage: ``storage_dir``, else ``<data_dir>/blobs``."""
        return self.storage_dir or self.data_dir / "blobs"

    @property
    def broker_dir(self) -> Path:
        """Folders of the embedded filesystem broker."""
        return self.data_dir / "broker"

    @property
    def is_filesystem_broker(self) -> bool:
        """The broker is the embedded filesystem one (``filesystem://``)."""
        return self.broker_url.startswith("filesystem:")

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Process-wide settings (cached; tests clear the cache after changing the env)."""
    return Settings()
