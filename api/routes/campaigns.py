"""Campaigns: start one on a system, follow its rounds, cancel it."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api.errors import problems
from api.routes import Id, IdempotencyKey, Limit, Offset, Service, link, repeated
from api.schemas import CampaignCreate, CampaignOut, Page
from services.models import CampaignRow
from services.service import SynthesisService

router = APIRouter(prefix="/campaigns", tags=["campaigns"])


def campaign_out(service: SynthesisService, row: CampaignRow) -> CampaignOut:
    return CampaignOut.of(row, core_hours=service.campaigns.spent_core_hours(row))


@router.post(
    "",
    status_code=201,
    response_model=CampaignOut,
    responses={
        201: {
            "links": {
                **link("getCampaign", campaign_id="$response.body#/id"),
                **link("cancelCampaign", campaign_id="$response.body#/id"),
            }
        },
        **repeated(CampaignOut),
        **problems(409),
    },
)
def create_campaign(
    body: CampaignCreate, service: Service, response: Response, idempotency_key: IdempotencyKey = None
) -> CampaignOut:
    """Queue a campaign: rounds of label, train, select and validate until its targets are met, its
    budget is spent or two rounds bring no improvement. With an ``Idempotency-Key`` a repeat returns
    the first campaign (200)."""
    row, created = service.campaigns.create(body.spec(), idempotency_key)
    if not created:
        response.status_code = 200
    return campaign_out(service, row)


@router.get("", response_model=Page[CampaignOut])
def list_campaigns(service: Service, limit: Limit = 50, offset: Offset = 0) -> Page[CampaignOut]:
    """Campaigns, newest first."""
    rows, total = service.campaigns.list(limit, offset)
    return Page(items=[campaign_out(service, r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{campaign_id}", response_model=CampaignOut, responses=problems(404))
def get_campaign(campaign_id: Id, service: Service) -> CampaignOut:
    """A campaign with every round's jobs, trainings, models and figures."""
    return campaign_out(service, service.campaigns.get(campaign_id))


@router.post("/{campaign_id}/cancel", response_model=CampaignOut, responses=problems(404, 409))
def cancel_campaign(campaign_id: Id, service: Service) -> CampaignOut:
    """Cancel a queued or running campaign (what it made stays); a finished one gives 409."""
    return campaign_out(service, service.campaigns.request_cancel(campaign_id))
