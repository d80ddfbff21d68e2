"""HF request schemas: what a study asks an HPC user to run, and what an upload answered."""
from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, Optional

from pydantic import BaseModel, Field

__all__ = ["HFRequestCasePublic", "HFRequestUploadPublic", "HFRequestPublic", "HFRequestsPublic", "RESULT_MEANING"]

#: What an uploaded result is taken to be (shown with every request).
RESULT_MEANING = (
    "Each uploaded file is taken as the OpenFAST run of this request's design point (the DISCON.IN of the "
    "bundle) at its load case. The service checks the file name, the channels, the duration, finite values "
    "and the mean wind; it cannot check which controller or deck produced the file."
)


class HFRequestCasePublic(BaseModel):
    case_id: str = Field(description="Name of the case: upload its output as <case_id>.outb (or .out).")
    run_name: Optional[str] = Field(None, description="The run the case is, named U<mean wind>_S<wind seed> as the "
                                                      "reference OpenFAST runs are (e.g. U14_S14001).")
    evaluation_id: Optional[int] = Field(None, description="The HF evaluation row the upload answers.")
    content_key: str
    state: Optional[Literal["pending", "running", "done", "failed"]] = Field(
        None, description="State of the evaluation row.")
    mean_wind: float = Field(description="Hub-height mean wind [m/s].")
    seed: int = Field(description="Wind (TurbSim) seed.")
    wave_seed: Optional[int] = Field(None, description="Wave seed.")
    duration: float = Field(description="Simulated time (TMax) [s]; the output must cover it.")
    transient: float = Field(description="Start-up dropped before the metrics [s].")
    expected_files: list[str] = Field(description="Accepted upload names.")
    load_case: dict[str, Any]


class HFRequestUploadPublic(BaseModel):
    file: str
    case_id: str
    evaluation_id: Optional[int] = None
    sha256: str
    size_bytes: int
    artifact: str = Field(description="Where the file is stored, relative to the artifact folder.")


class HFRequestPublic(BaseModel):
    id: int
    study_id: int
    study_status: Optional[str] = Field(None, description="Status of the study that published the request.")
    status: Literal["pending", "uploaded", "done"] = Field(
        description="pending: waiting for the upload; uploaded: the results are stored and the study resumed; "
                    "done: the study used them.")
    created_at: datetime
    updated_at: datetime
    uploaded_at: Optional[datetime] = None
    backend: dict[str, Any] = Field(description="Backend name and the version label of the results (content keys).")
    design: dict[str, Any] = Field(description="The design point to simulate: controller variables (ROSCO tuning "
                                               "inputs) and plant parameters.")
    channels: list[str] = Field(description="OpenFAST channels every output must hold.")
    cases: list[HFRequestCasePublic]
    bundle_url: str = Field(description="GET: the bundle (.zip) with manifest.json, DISCON.IN and the inputs.")
    results_url: str = Field(description="POST (multipart, field 'files'): one output file per case.")
    uploads: Optional[list[HFRequestUploadPublic]] = Field(None, description="The accepted files, once answered.")
    meaning: str = Field(RESULT_MEANING, description="What an uploaded result is taken to be.")


class HFRequestsPublic(BaseModel):
    data: list[HFRequestPublic]
    count: int = Field(description="Number of requests matching (all pages).")
