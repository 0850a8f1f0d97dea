"""docker-compose.yml and the Dockerfile, checked for structure (Docker cannot run here): the
scale-out topology of DESIGN.md §7 with commands the `ladder` CLI really accepts."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
import yaml

from backend.cli import build_parser

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def dockerfile() -> str:
    return (REPO / "Dockerfile").read_text()


LADDER_SERVICES = ("migrate", "api", "worker")
MONITORING_SERVICES = ("prometheus", "grafana")


def test_compose_runs_postgres_a_one_shot_migration_the_api_and_workers(compose):
    services = compose["services"]
    assert set(services) == {"db", *LADDER_SERVICES, *MONITORING_SERVICES}
    assert services["db"]["image"].startswith("postgres:")
    assert "pg_isready" in " ".join(services["db"]["healthcheck"]["test"])
    assert services["migrate"]["depends_on"]["db"]["condition"] == "service_healthy"
    assert services["migrate"]["restart"] == "no"
    for name in ("api", "worker"):
        assert services[name]["depends_on"] == {
            "migrate": {"condition": "service_completed_successfully"}
        }


def test_every_ladder_service_uses_the_same_database_and_data_volume(compose):
    services = compose["services"]
    db_env = services["db"]["environment"]
    for name in LADDER_SERVICES:
        service = services[name]
        assert service["build"] == "." and service["image"] == "ladder:latest"
        url = service["environment"]["DATABASE_URL"]
        assert url.startswith("postgresql+psycopg://") and "@db:5432/" in url
        assert url.rsplit("/", 1)[1] == db_env["POSTGRES_DB"]
        assert service["environment"]["LADDER_DATA_DIR"] == "/data"
        assert "ladder-data:/data" in service["volumes"]
    assert set(compose["volumes"]) == {"pg-data", "ladder-data", "prometheus-data", "grafana-data"}


def test_the_worker_service_scales_no_fixed_name_no_host_port(compose):
    worker = compose["services"]["worker"]
    assert "container_name" not in worker and "ports" not in worker
    assert "deploy" not in worker or "replicas" not in worker.get("deploy", {})
    grace = re.fullmatch(r"(\d+)s", worker["stop_grace_period"])
    assert grace and int(grace.group(1)) >= 30  # time to finish or release the job in hand
    assert compose["services"]["api"]["ports"] == ["${LADDER_PORT:-8000}:8000"]


@pytest.mark.parametrize("service", LADDER_SERVICES)
def test_service_commands_are_real_ladder_commands(compose, service):
    command = compose["services"][service]["command"]
    assert command[0] == "ladder"
    args = build_parser().parse_args(command[1:])  # SystemExit on an unknown command or flag
    assert callable(args.func)


def test_the_dockerfile_installs_what_the_package_and_migrations_need(dockerfile):
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = re.fullmatch(r">=3\.(\d+)", project["requires-python"])
    base = re.search(r"^FROM python:3\.(\d+)", dockerfile, re.MULTILINE)
    assert wanted and base and int(base.group(1)) >= int(wanted.group(1))
    copied = set(re.findall(r"^COPY (\S+) ", dockerfile, re.MULTILINE))
    for needed in ("backend", "worker", "migrations", "alembic.ini", "frontend", "pyproject.toml"):
        assert needed in copied, f"the image lacks {needed}"
        assert (REPO / needed).exists()
    assert "download.pytorch.org/whl/cpu" in dockerfile  # CPU torch, not the CUDA wheels
    assert re.search(r'^CMD \["ladder", "serve", "--host", "0\.0\.0\.0"', dockerfile, re.M)
    assert not (REPO / ".dockerignore").read_text().count("migrations")


def _mounts(service: dict) -> dict[str, str]:
    """container path -> host path of a service's bind mounts from the repository."""
    out = {}
    for volume in service.get("volumes", []):
        source, target = volume.split(":")[:2]
        if source.startswith("./"):
            out[target] = source
    return out


def test_prometheus_scrapes_the_api_with_the_token_the_api_checks(compose):
    services = compose["services"]
    prometheus = services["prometheus"]
    mounts = _mounts(prometheus)
    config = yaml.safe_load((REPO / mounts["/etc/prometheus/prometheus.yml"]).read_text())
    (job,) = config["scrape_configs"]
    assert job["metrics_path"] == "/metrics"
    assert job["static_configs"] == [{"targets": ["api:8000"]}]
    token_file = job["authorization"]["credentials_file"]
    (config_ref,) = prometheus["configs"]
    assert config_ref["target"] == token_file
    token = compose["configs"][config_ref["source"]]["content"]
    assert services["api"]["environment"]["LADDER_METRICS_TOKEN"] == token
    assert prometheus["ports"][0].startswith("127.0.0.1:")  # Prometheus has no auth of its own
    # The api's other settings are the shared ones (the merge kept them).
    assert services["api"]["environment"]["LADDER_DATA_DIR"] == "/data"


def test_grafana_provisions_the_prometheus_source_and_the_dashboard(compose):
    grafana = compose["services"]["grafana"]
    mounts = _mounts(grafana)
    provisioning = REPO / mounts["/etc/grafana/provisioning"]
    (source,) = yaml.safe_load((provisioning / "datasources/prometheus.yml").read_text())[
        "datasources"
    ]
    assert source["url"] == "http://prometheus:9090"
    (provider,) = yaml.safe_load((provisioning / "dashboards/ladder.yml").read_text())["providers"]
    dashboards = REPO / mounts[provider["options"]["path"]]
    dashboard = json.loads((dashboards / "ladder.json").read_text())
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == f"{provider['options']['path']}/ladder.json"
    panels = [p for p in dashboard["panels"] if p["type"] != "row"]
    assert panels and all(p["datasource"]["uid"] == source["uid"] for p in panels)


def test_the_dashboard_queries_only_metrics_that_ladder_exports():
    from backend import metrics

    exported = {"up"}
    for metric in metrics.REGISTRY.collect():
        exported |= {
            metric.name,
            *(f"{metric.name}{s}" for s in ("_total", "_bucket", "_sum", "_count")),
        }
    exported |= {  # read from the database at scrape time (metrics.DatabaseCollector)
        "ladder_metrics_database_up",
        "ladder_jobs",
        "ladder_assignment_leases_total",
        "ladder_assignment_leases_open",
        "ladder_runs",
    }
    dashboard = json.loads((REPO / "deploy/grafana/dashboards/ladder.json").read_text())
    queried = set()
    for panel in dashboard["panels"]:
        for target in panel.get("targets", []):
            queried |= set(re.findall(r"\b(ladder_\w+|up)\{?", target["expr"]))
    assert queried - exported == set()
    wanted = (
        "ladder_labels_total",
        "ladder_submissions_total",
        "ladder_assignment_leases_total",
        "ladder_jobs",
        "ladder_job_failures_total",
        "ladder_job_duration_seconds_bucket",
        "ladder_login_failures_total",
        "ladder_login_throttled_total",
    )
    assert set(wanted) <= queried
