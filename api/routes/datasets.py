"""Datasets: what a synthesis job wrote (rows, shards, schema, histograms) and its shard files."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse

from api.errors import problems
from api.routes import Service
from api.schemas import DatasetOut

router = APIRouter(prefix="/datasets", tags=["datasets"], responses=problems(404))


@router.get("/{dataset_id}", response_model=DatasetOut)
def get_dataset(dataset_id: str, service: Service) -> DatasetOut:
    """Rows, sample status counts, committed shards and the Arrow schema of a dataset."""
    return DatasetOut(**service.dataset_summary(dataset_id))


@router.get("/{dataset_id}/histograms")
def get_dataset_histograms(
    dataset_id: str, service: Service, bins: Annotated[int, Query(ge=2, le=200)] = 20
) -> dict[str, Any]:
    """Histograms of the sampled states (all rows) and of IPOPT iterations and solve time (ok rows)."""
    return service.dataset_histograms(dataset_id, bins)


@router.get("/{dataset_id}/shards/{index}", response_class=FileResponse)
def download_shard(dataset_id: str, index: int, service: Service) -> FileResponse:
    """The committed Parquet file of one shard."""
    path = service.shard_file(dataset_id, index)
    return FileResponse(path, media_type="application/vnd.apache.parquet", filename=path.name)
