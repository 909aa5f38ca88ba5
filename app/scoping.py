"""Project scoping: the one place that decides whether an API key may see a row.

A key is global or scoped to one project (:meth:`app.auth.Principal.can_see`). Every
lookup of a project-owned row by id goes through a ``visible_*`` function here, which
answers 404 -- never 403 -- for rows of projects the key may not see, so a scoped key
cannot probe for other projects' ids.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.db.tables import FrameRow, Job, ModelVersion, Project, ReviewItem, SequenceRow
from app.problems import not_found
from models.classmap import ClassMap


def visible_project(session: Session, principal: Principal, project_id: int) -> Project:
    """The project if it exists and the key may see it; 404 otherwise (scoped keys see one)."""
    project = session.get(Project, project_id) if principal.can_see(project_id) else None
    if project is None:
        raise not_found("project", project_id)
    return project


def visible_sequence(session: Session, principal: Principal, sequence_id: int) -> SequenceRow:
    """The sequence if the key may see its project; 404 otherwise."""
    s = session.get(SequenceRow, sequence_id)
    if s is None or not principal.can_see(s.project_id):
        raise not_found("sequence", sequence_id)
    return s


def visible_model(session: Session, principal: Principal, model_id: int) -> ModelVersion:
    """The model version if the key may see its project; 404 otherwise."""
    m = session.get(ModelVersion, model_id)
    if m is None or not principal.can_see(m.project_id):
        raise not_found("model version", model_id)
    return m


def visible_job(session: Session, principal: Principal, job_id: int) -> Job:
    """The job if the key may see its project; 404 otherwise."""
    job = session.get(Job, job_id)
    if job is None or not principal.can_see(job.project_id):
        raise not_found("job", job_id)
    return job


def visible_review_item(
    session: Session, principal: Principal, item_id: int, lock: bool = False
) -> ReviewItem:
    """The review item (row-locked with ``lock``) if the key may see its project; else 404."""
    item = session.get(ReviewItem, item_id, with_for_update=lock)
    if item is None or not principal.can_see(item.project_id):
        raise not_found("review item", item_id)
    return item


def get_frame(session: Session, sequence_id: int, index: int) -> FrameRow:
    """Frame ``index`` of a sequence the caller already checked; 404 when there is none."""
    f = session.scalar(
        select(FrameRow).where(FrameRow.sequence_id == sequence_id, FrameRow.index == index)
    )
    if f is None:
        raise not_found(f"frame {index} of sequence", sequence_id)
    return f


def project_class_map(p: Project) -> ClassMap:
    """The project's class map, parsed from the YAML stored with it."""
    return ClassMap.from_yaml_text(p.class_map_yaml, name=p.class_map_name)
