"""Datasets: what a synthesis job wrote (rows, shards, schema, histograms) and its shard files."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse

from api.errors import problems
from api.routes import Id, Number, Service
from api.schemas import DatasetOut, HistogramsOut

router = APIRouter(prefix="/datasets", tags=["datasets"], responses=problems(404))


@router.get("/{dataset_id}", response_model=DatasetOut)
def get_dataset(dataset_id: Id, service: Service) -> DatasetOut:
    """Rows, sample status counts, committed shards and the Arrow schema of a dataset."""
    return DatasetOut(**service.dataset_summary(dataset_id))


@router.get("/{dataset_id}/histograms", response_model=HistogramsOut)
def get_dataset_histograms(
    dataset_id: Id, service: Service, bins: Annotated[int, Query(ge=2, le=200, description="bins per histogram")] = 20
) -> HistogramsOut:
    """Histograms of the sampled states (all rows) and of IPOPT iterations and solve time (ok rows)."""
    return HistogramsOut(**service.dataset_histograms(dataset_id, bins))


@router.get(
    "/{dataset_id}/shards/{index}",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/vnd.apache.parquet": {"schema": {"type": "string", "format": "binary"}}}}
    },
)
def get_shard_file(dataset_id: Id, index: Number, service: Service) -> FileResponse:
    """The committed Parquet file of one shard."""
    path = service.shard_file(dataset_id, index)
    return FileResponse(path, media_type="application/vnd.apache.parquet", filename=path.name)
