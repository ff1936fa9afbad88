"""docker-compose.yml: validated by Debian's docker-compose (no engine needed) and checked against the settings."""

import os
import re
import shutil
import subprocess

import pytest
import yaml

from inclet.encoder.settings import EncoderSettings
from inclet.trainer.settings import TrainerSettings
from tests.stack._engine import compose_env
from tests.stack._static import ROOT, Dockerfile

COMPOSE = ROOT / "docker-compose.yml"
SETTINGS = {"encoder": (EncoderSettings, "INCLET_ENCODER_"), "trainer": (TrainerSettings, "INCLET_TRAINER_")}
# A secret may only reach the file as an interpolated variable, never as a literal.
SECRET_KEY = re.compile(r"TOKEN|SECRET|PASSWORD|KEY", re.IGNORECASE)
INTERPOLATED = re.compile(r"^\$\{[A-Z0-9_]+(:?-)?\}$")


def compose(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    binary = shutil.which("docker-compose")
    if binary is None:
        if os.environ.get("INCLET_STACK_REQUIRE_COMPOSE"):
            pytest.fail("docker-compose is not installed (make test installs Debian's package)")
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    return subprocess.run(
        [binary, "-f", str(COMPOSE), *args],
        env=compose_env(**(env or {})),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture(scope="module")
def spec() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_file_validates() -> None:
    for args in (("config", "-q"), ("--profile", "tensorboard", "config", "-q"), ("--profile", "ray", "config", "-q")):
        result = compose(*args)
        assert result.returncode == 0, result.stderr
        assert "WARNING" not in result.stderr, result.stderr


def test_interpolation_defaults_and_overrides() -> None:
    result = compose("config")
    assert result.returncode == 0, result.stderr
    resolved = yaml.safe_load(result.stdout)["services"]
    encoder, trainer = resolved["encoder"]["environment"], resolved["trainer"]["environment"]
    assert encoder["INCLET_ENCODER_MODEL"] == "smollm2"
    assert encoder["INCLET_ENCODER_REDIS_URL"] == "redis://redis:6379/0"
    assert trainer["INCLET_TRAINER_ENCODER_URL"] == "http://encoder:8000"
    # no token configured: the variables are empty, which the services read as "no authentication"
    assert encoder["INCLET_ENCODER_API_TOKEN"] == "" and trainer["INCLET_TRAINER_API_TOKEN"] == ""
    assert encoder.get("INCLET_ENCODER_TORCH_THREADS") is None  # unset here: not passed, the default applies

    result = compose(
        "config",
        env={"INCLET_ENCODER_MODEL": "meta-llama/Llama-3.1-8B-Instruct", "INCLET_API_TOKEN": "s3cret",
             "INCLET_ENCODER_TORCH_THREADS": "3"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    resolved = yaml.safe_load(result.stdout)["services"]
    encoder, trainer = resolved["encoder"]["environment"], resolved["trainer"]["environment"]
    assert encoder["INCLET_ENCODER_MODEL"] == "meta-llama/Llama-3.1-8B-Instruct"
    assert encoder["INCLET_ENCODER_TORCH_THREADS"] == "3"
    token_vars = (encoder["INCLET_ENCODER_API_TOKEN"], trainer["INCLET_TRAINER_API_TOKEN"],
                  trainer["INCLET_TRAINER_ENCODER_TOKEN"])  # fmt: skip
    assert token_vars == ("s3cret",) * 3  # the trainer's client sends the encoder's token


def test_base_images_public_by_default_local_by_env_file() -> None:
    def resolved(*args: str) -> dict:
        result = compose(*args, "config")
        assert result.returncode == 0, result.stderr
        return yaml.safe_load(result.stdout)["services"]

    def bases(services: dict) -> tuple[str, dict, dict]:
        return services["redis"]["image"], services["encoder"]["build"]["args"], services["trainer"]["build"]["args"]

    public = {"PYTHON_IMAGE": "python:3.11-slim", "TORCH_INDEX_URL": "https://download.pytorch.org/whl/cpu"}
    assert bases(resolved()) == ("redis:7-alpine", public, public)
    local = {"PYTHON_IMAGE": "inclet-local/python:3.11-slim", "TORCH_INDEX_URL": ""}
    assert bases(resolved("--env-file", "docker/local.env")) == ("inclet-local/redis:7", local, local)
    # the images docker/local.env names are the ones docker/build-local-bases.sh builds
    script = (ROOT / "docker" / "build-local-bases.sh").read_text()
    assert "build inclet-local/python:3.11-slim python.Dockerfile" in script
    assert "build inclet-local/redis:7 redis.Dockerfile" in script


def test_the_encoder_scales_to_replicas_on_a_port_range(spec: dict) -> None:
    """`--scale encoder=2` needs no fixed container name and a host port range, one port per replica."""
    assert "container_name" not in spec["services"]["encoder"]
    result = compose("config", env={"INCLET_ENCODER_PUBLISH": "127.0.0.1:8000-8001"})
    assert result.returncode == 0, result.stderr
    ports = yaml.safe_load(result.stdout)["services"]["encoder"]["ports"]
    assert ports == ["127.0.0.1:8000-8001:8000/tcp"]


@pytest.mark.parametrize("service", SETTINGS)
def test_every_setting_is_configurable(spec: dict, service: str) -> None:
    """Each settings field has its variable in the service's environment, and no variable is a typo."""
    settings_cls, prefix = SETTINGS[service]
    environment = spec["services"][service]["environment"]
    names = {k for k in environment if k.startswith(prefix)}
    assert names == {prefix + field.upper() for field in settings_cls.model_fields}


@pytest.mark.parametrize("service", SETTINGS)
def test_ports_match_settings_and_images(spec: dict, service: str) -> None:
    settings_cls, prefix = SETTINGS[service]
    port = settings_cls.model_fields["port"].default
    definition = spec["services"][service]
    assert str(definition["environment"][prefix + "PORT"]) == str(port)
    assert definition["environment"][prefix + "HOST"] == "0.0.0.0"
    assert any(str(p).endswith(f":{port}") for p in definition["ports"])
    assert f":{port}/healthz" in " ".join(definition["healthcheck"]["test"])
    image = Dockerfile.parse(ROOT / definition["build"]["dockerfile"])
    assert image.all("EXPOSE") == [str(port)]
    assert definition["build"]["context"] == "."


def test_trainer_reaches_the_encoder_by_service_name(spec: dict) -> None:
    url = spec["services"]["trainer"]["environment"]["INCLET_TRAINER_ENCODER_URL"]
    assert f"http://encoder:{EncoderSettings.model_fields['port'].default}" in url


def test_dependencies_wait_for_health(spec: dict) -> None:
    services = spec["services"]
    assert "redis-cli" in services["redis"]["healthcheck"]["test"]
    assert services["encoder"]["depends_on"] == {"redis": {"condition": "service_healthy"}}
    assert services["trainer"]["depends_on"] == {"encoder": {"condition": "service_healthy"}}
    for name in ("redis", "encoder", "trainer"):
        assert "healthcheck" in services[name], name
    assert services["tensorboard"]["profiles"] == ["tensorboard"]
    assert services["ray-worker"]["depends_on"] == {"ray-head": {"condition": "service_healthy"}}
    assert "health-check" in services["ray-head"]["healthcheck"]["test"]


def test_the_ray_profile_is_a_cluster_the_trainer_joins(spec: dict) -> None:
    """A head and a worker on the trainer's image (Ray's workers import its code) sharing the runs volume (every
    node writes run folders); docker/ray.env turns the profile on and points the trainer at the head."""
    services = spec["services"]
    head, worker = services["ray-head"], services["ray-worker"]
    assert head["profiles"] == worker["profiles"] == ["ray"]
    assert head["image"] == worker["image"] == services["trainer"]["image"]
    assert head["build"] == worker["build"] == services["trainer"]["build"]
    assert head["entrypoint"][:3] == ["ray", "start", "--head"] and "--port=6379" in head["entrypoint"]
    assert "--address=ray-head:6379" in worker["entrypoint"]
    assert (
        services["trainer"]["volumes"][0] in head["volumes"] and services["trainer"]["volumes"][0] in worker["volumes"]
    )
    for name in ("trainer", "ray-head", "ray-worker"):  # one authentication mode for every node and the driver
        assert services[name]["environment"]["RAY_AUTH_MODE"] == "${INCLET_RAY_AUTH_MODE:-disabled}", name

    result = compose("--env-file", "docker/ray.env", "config")
    assert result.returncode == 0, result.stderr
    resolved = yaml.safe_load(result.stdout)["services"]
    assert {"ray-head", "ray-worker"} <= set(resolved)
    assert resolved["trainer"]["environment"]["INCLET_TRAINER_RAY_ADDRESS"] == "ray-head:6379"
    plain = yaml.safe_load(compose("config").stdout)["services"]
    assert plain["trainer"]["environment"].get("INCLET_TRAINER_RAY_ADDRESS") is None  # a local Ray by default


def test_named_volumes(spec: dict) -> None:
    services, volumes = spec["services"], set(spec["volumes"])

    def named(service: str) -> dict[str, str]:
        out = {}
        for mount in services[service]["volumes"]:
            source, target = mount.split(":")[:2]
            out[target] = source
        return out

    assert named("redis")["/data"] in volumes
    assert named("encoder")["/home/inclet/.cache"] in volumes  # model caches
    runs = named("trainer")["/data/runs"]
    assert runs in volumes and spec["services"]["trainer"]["environment"]["INCLET_TRAINER_RUNS_DIR"] == "/data/runs"
    assert named("tensorboard")["/data/runs"] == runs  # TensorBoard reads the runs volume


def test_no_secrets_in_the_file(spec: dict) -> None:
    for name, service in spec["services"].items():
        for key, value in (service.get("environment") or {}).items():
            if SECRET_KEY.search(key) and "MAX_NEW_TOKENS" not in key and value is not None:
                assert INTERPOLATED.match(str(value)), f"{name}: {key} must come from the environment, not the file"
