"""Projects: create (global admin), list, get, update settings (admin), set frame splits."""

from __future__ import annotations

import math

from fastapi import APIRouter, status
from sqlalchemy import func, select, update

from app.db.audit import record
from app.db.tables import FrameRow, Project, SequenceRow, utcnow
from app.deps import Admin, Annotator, ProjectId, SessionDep, SettingsDep
from app.enums import Split
from app.problems import Problem, conflict
from app.schemas import ProjectCreate, ProjectOut, ProjectSettings, SplitRequest, SplitResult
from app.scoping import visible_project
from models.classmap import ClassMap
from models.errors import DataError

router = APIRouter(tags=["projects"])


def project_out(p: Project) -> ProjectOut:
    num_classes = ClassMap.from_yaml_text(p.class_map_yaml, name=p.class_map_name).num_classes
    return ProjectOut(
        id=p.id,
        name=p.name,
        class_map_name=p.class_map_name,
        task_type=p.task_type,
        teacher_ranges=list(p.teacher_ranges),
        student_past=p.student_past,
        student_future=p.student_future,
        lambda_=p.lambda_,
        theta=p.theta,
        retrain_after_n_accepted=p.retrain_after_n_accepted,
        retrain_cron=p.retrain_cron,
        retrain_params=dict(p.retrain_params or {}),
        review_settings=dict(p.review_settings),
        num_classes=num_classes,
        created_at=p.created_at,
        updated_at=p.updated_at,
    )


CLEARABLE = frozenset({"retrain_after_n_accepted", "retrain_cron", "retrain_params"})


def _apply_settings(p: Project, body: ProjectSettings) -> None:
    """Set the fields the request named; ``null`` clears only the optional retrain policy.

    ``retrain_params`` is replaced as a whole (only the knobs it names are stored)."""
    for key, value in body.model_dump(exclude_unset=True).items():
        if value is None and key not in CLEARABLE:
            name = "lambda" if key == "lambda_" else key
            raise Problem(422, "validation", f"{name}: may not be null", field=name)
        if key == "retrain_params":
            given = body.retrain_params
            value = {} if given is None else given.model_dump(exclude_none=True)
        setattr(p, key, value)


@router.post(
    "/projects",
    status_code=status.HTTP_201_CREATED,
    response_model=ProjectOut,
    response_model_by_alias=True,
    summary="Create a project (global admin)",
)
def create_project(
    body: ProjectCreate, session: SessionDep, settings: SettingsDep, principal: Admin
) -> ProjectOut:
    """A new project; lambda and theta default to the CLI's (``CONCORD_CONCORDANCE_*``)."""
    if not principal.is_global:
        raise Problem(403, "forbidden", "only a global admin key may create projects")
    if body.class_map == "custom":
        if not body.class_map_yaml:
            raise Problem(
                422,
                "validation",
                "class_map_yaml is required with class_map='custom'",
                field="class_map_yaml",
            )
        try:
            cmap = ClassMap.from_yaml_text(
                body.class_map_yaml, name="custom", path="class_map_yaml"
            )
        except (DataError, ValueError, TypeError, KeyError, AttributeError) as exc:
            raise Problem(
                422, "class-map", f"class_map_yaml: {exc}", field="class_map_yaml"
            ) from None
        yaml_text, cmap_name = body.class_map_yaml, cmap.name
    else:
        if body.class_map_yaml:
            raise Problem(
                422, "validation", "class_map_yaml needs class_map='custom'", field="class_map_yaml"
            )
        cmap = ClassMap.builtin(body.class_map)
        yaml_text, cmap_name = cmap.to_yaml(), body.class_map
    if session.scalar(select(Project.id).where(Project.name == body.name)) is not None:
        raise conflict(f"a project named {body.name!r} exists", field="name")
    p = Project(
        name=body.name,
        class_map_name=cmap_name,
        class_map_yaml=yaml_text,
        task_type=body.task_type,
        lambda_=settings.concordance_lambda,
        theta=settings.concordance_theta,
        retrain_params={},
        review_settings={},
    )
    _apply_settings(
        p,
        ProjectSettings.model_validate(
            body.model_dump(
                include=set(ProjectSettings.model_fields), exclude_unset=True, by_alias=True
            )
        ),
    )
    session.add(p)
    session.flush()
    record(session, principal.key_id, "project.create", "project", p.id, name=p.name)
    return project_out(p)


@router.get(
    "/projects",
    response_model=list[ProjectOut],
    response_model_by_alias=True,
    summary="Projects this key may see",
)
def list_projects(session: SessionDep, principal: Annotator) -> list[ProjectOut]:
    q = select(Project).order_by(Project.id)
    if principal.project_id is not None:
        q = q.where(Project.id == principal.project_id)
    return [project_out(p) for p in session.scalars(q)]


@router.get("/projects/{project_id}", response_model=ProjectOut, response_model_by_alias=True)
def get_project(project_id: ProjectId, session: SessionDep, principal: Annotator) -> ProjectOut:
    return project_out(visible_project(session, principal, project_id))


@router.patch(
    "/projects/{project_id}",
    response_model=ProjectOut,
    response_model_by_alias=True,
    summary="Update concordance and retraining settings (admin)",
)
def update_project(
    project_id: ProjectId, body: ProjectSettings, session: SessionDep, principal: Admin
) -> ProjectOut:
    p = visible_project(session, principal, project_id)
    _apply_settings(p, body)
    p.updated_at = utcnow()
    record(
        session,
        principal.key_id,
        "project.update",
        "project",
        p.id,
        changes=body.model_dump(exclude_unset=True, by_alias=True),
    )
    session.flush()
    return project_out(p)


@router.put(
    "/projects/{project_id}/split",
    response_model=SplitResult,
    summary="Set frame splits: explicit frames and/or the first X% of each sequence",
)
def set_split(
    project_id: ProjectId, body: SplitRequest, session: SessionDep, principal: Annotator
) -> SplitResult:
    visible_project(session, principal, project_id)
    if body.labeled_percent is None and not body.frames:
        raise Problem(422, "validation", "give labeled_percent and/or frames", field="body")
    seq_q = select(SequenceRow).where(SequenceRow.project_id == project_id)
    if body.sequence_ids:
        seq_q = seq_q.where(SequenceRow.id.in_(body.sequence_ids))
    seqs = list(session.scalars(seq_q))
    if body.sequence_ids and len(seqs) != len(set(body.sequence_ids)):
        missing = sorted(set(body.sequence_ids) - {s.id for s in seqs})
        raise Problem(
            422,
            "validation",
            f"sequences {missing} are not in project {project_id}",
            field="sequence_ids",
        )
    if body.labeled_percent is not None:
        for s in seqs:
            cut = math.ceil(body.labeled_percent / 100.0 * s.frame_count)
            unlabeled_head = session.scalar(
                select(func.min(FrameRow.index)).where(
                    FrameRow.sequence_id == s.id,
                    FrameRow.index < cut,
                    FrameRow.label_blob.is_(None),
                    FrameRow.split != Split.VALIDATION,
                )
            )
            if unlabeled_head is not None:
                raise Problem(
                    422,
                    "unlabeled-frame",
                    f"sequence {s.id} frame {unlabeled_head} has no labels and cannot be labeled",
                    field="labeled_percent",
                )
            base = update(FrameRow).where(
                FrameRow.sequence_id == s.id, FrameRow.split != Split.VALIDATION
            )
            session.execute(base.where(FrameRow.index < cut).values(split=Split.LABELED.value))
            session.execute(base.where(FrameRow.index >= cut).values(split=Split.UNLABELED.value))
    for fs in body.frames or []:
        frame = session.scalar(
            select(FrameRow)
            .join(SequenceRow)
            .where(
                SequenceRow.project_id == project_id,
                FrameRow.sequence_id == fs.sequence_id,
                FrameRow.index == fs.index,
            )
        )
        if frame is None:
            raise Problem(
                422,
                "validation",
                f"frame {fs.index} of sequence {fs.sequence_id} is not in project {project_id}",
                field="frames",
            )
        if fs.split in (Split.LABELED, Split.VALIDATION) and frame.label_blob is None:
            raise Problem(
                422,
                "unlabeled-frame",
                f"frame {fs.index} of sequence {fs.sequence_id} has no labels; it cannot be "
                f"{fs.split}",
                field="frames",
            )
        frame.split = fs.split
    session.flush()
    rows = session.execute(
        select(FrameRow.split, func.count())
        .join(SequenceRow)
        .where(SequenceRow.project_id == project_id)
        .group_by(FrameRow.split)
    ).all()
    counts = {str(s): 0 for s in Split} | {s: int(n) for s, n in rows}
    record(
        session,
        principal.key_id,
        "project.split",
        "project",
        project_id,
        labeled_percent=body.labeled_percent,
        frames=len(body.frames or []),
    )
    return SplitResult(counts=counts)
