"""openapi/openapi.json is what `pickbrain openapi` generates from the code: regenerate it when this fails."""
from __future__ import annotations

import json

from service.cli.openapi import DEFAULT_PATH, generate


def test_openapi_document_is_current():
    assert DEFAULT_PATH.exists(), "openapi/openapi.json missing: run `pickbrain openapi`"
    assert DEFAULT_PATH.read_text() == generate(), "openapi/openapi.json is stale: run `pickbrain openapi`"


def test_openapi_covers_the_contract_surface():
    paths = json.loads(DEFAULT_PATH.read_text())["paths"]
    for path, method in [("/v1/plan", "post"), ("/v1/step", "post"), ("/v1/retrieve", "post"),
                         ("/v1/scenes", "post"), ("/v1/experiences", "get"), ("/v1/experiences", "post"),
                         ("/v1/experiences/{experience_id}", "get"), ("/v1/experiences/{experience_id}", "delete"),
                         ("/v1/experiences:build", "post"), ("/v1/jobs/{job_id}", "get"), ("/v1/plans", "get"),
                         ("/v1/render", "post"), ("/healthz", "get"), ("/readyz", "get"), ("/metrics", "get")]:
        assert method in paths.get(path, {}), f"{method.upper()} {path} missing"
