"""The pass/fail policy new decisions are made under."""

from fastapi import APIRouter

from ...models import Policy
from ...schemas import PolicyPublic
from ..deps import ReadAccess, SessionDep, StateDep
from ..responses import READ_ERRORS

router = APIRouter(prefix="/v1/policy", tags=["policy"], dependencies=[ReadAccess],
                   responses=READ_ERRORS)


@router.get("", response_model=PolicyPublic, summary="The configured policy (stored decisions keep theirs)")
def read_policy(state: StateDep, session: SessionDep):
    return PolicyPublic.of(session.get(Policy, state.policy.id))
