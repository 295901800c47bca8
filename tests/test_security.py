"""Zenoh security on loopback: a run's TLS certificates, passwords and access control.

A router with the files of :func:`services.secure.write_secrets` runs in this
process on a free port; clients connect as the services do
(:func:`services.transport.open_zenoh`), as the roles or as strangers.
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
x509 = pytest.importorskip("cryptography.x509", reason="cryptography is not installed")

from services.config import TransportConfig  # noqa: E402
from services.secure import (  # noqa: E402
    IDENTITIES,
    ROLES,
    SecureFiles,
    identity_files,
    write_configs,
    write_secrets,
)
from services.transport import ZenohTransport, open_zenoh, read_credentials  # noqa: E402
from services.transport import zenoh_config as make_zenoh_config  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RUN = "sec"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> SecureFiles:
    return write_secrets(tmp_path_factory.mktemp("secure") / "run", RUN)


@pytest.fixture(scope="module")
def stranger_files(tmp_path_factory) -> SecureFiles:
    """Another run's CA, certificates and passwords."""
    return write_secrets(tmp_path_factory.mktemp("secure") / "other", RUN)


@pytest.fixture
def router(files, free_port):
    endpoint = f"tls/127.0.0.1:{free_port}"
    config = TransportConfig(zenoh_config=files.router_config)
    session = zenoh.open(make_zenoh_config(config, mode="router", listen=[endpoint]))
    yield endpoint
    session.close()


def role_config(endpoint: str, files: SecureFiles, role: str, credentials=None) -> TransportConfig:
    return TransportConfig(
        connect=[endpoint],
        zenoh_config=files.client_config(role),
        credentials_file=credentials or files.credentials_file(role),
    )


def wait_until(predicate, timeout_s=5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# ---- the files ---------------------------------------------------------------------------
def test_secrets_are_private_and_the_certificates_chain_to_the_run_ca(files, stranger_files):
    d = files.directory
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = sorted(p.name for p in d.iterdir())
    assert names == sorted(
        ["ca.pem", "users.txt", "router.json5", "router-client.json5"]
        + [f"{r}.{ext}" for r in IDENTITIES for ext in ("pem", "key", "credentials")]
        + [f"{r}.json5" for r in ROLES]
    )
    assert sorted(p.name for p in files.paths()) == names
    for p in d.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p.name
    ca = x509.load_pem_x509_certificate(files.ca.read_bytes())
    other_ca = x509.load_pem_x509_certificate(stranger_files.ca.read_bytes())
    for name in ("router", *ROLES):
        cert = x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        with pytest.raises(Exception):  # noqa: B017 (cryptography raises InvalidSignature etc.)
            cert.verify_directly_issued_by(other_ca)
        cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
        assert cn == name
    router_cert = x509.load_pem_x509_certificate((d / "router.pem").read_bytes())
    sans = router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    assert [str(a) for a in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    # One user:password line per identity (the roles and the router's own login); the router's
    # dictionary holds them all; no config does.
    lines = [files.credentials_file(r).read_text().strip() for r in IDENTITIES]
    assert [read_credentials(files.credentials_file(r))[0] for r in IDENTITIES] == list(IDENTITIES)
    assert (d / "users.txt").read_text().split() == lines
    passwords = [line.partition(":")[2] for line in lines]
    assert len(set(passwords)) == len(IDENTITIES) and min(len(p) for p in passwords) >= 24
    other = [stranger_files.credentials_file(r).read_text() for r in IDENTITIES]
    assert not set(lines) & {o.strip() for o in other}
    for config in (files.router_config, *(files.client_config(r) for r in IDENTITIES)):
        text = config.read_text()
        assert not any(p in text for p in passwords)
        zenoh.Config.from_file(str(config))  # zenoh reads it


def test_deploy_configs_are_the_generated_ones(tmp_path):
    """deploy/zenoh/ is ``python -m services.secure deploy/zenoh --configs-only``'s output."""
    write_configs(tmp_path, "*", "/run/secrets/bpp")
    deploy = ROOT / "deploy" / "zenoh"
    assert sorted(p.name for p in deploy.glob("*.json5")) == sorted(
        p.name for p in tmp_path.iterdir()
    )
    for p in tmp_path.iterdir():
        assert (deploy / p.name).read_text() == p.read_text(), p.name
    acl = json.loads((deploy / "router.json5").read_text().split("\n", 1)[1])["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"


def test_credentials_file_must_be_one_user_password_line(tmp_path):
    path = tmp_path / "c"
    for text in ("", "nopassword", ":pw", "user:", "a:b\nc:d"):
        path.write_text(text)
        with pytest.raises(ValueError, match="user:password"):
            read_credentials(path)
    path.write_text("actor:s3:cret\n")
    assert read_credentials(path) == ("actor", "s3:cret")
    with pytest.raises(ValueError, match="No such file"):
        read_credentials(tmp_path / "absent")


def test_the_command_line_writes_secrets_or_configs_only(tmp_path, capsys):
    from services.secure import main

    assert main([str(tmp_path / "s"), "--run-id", "r1", "--host", "router", "--mount", "/m"]) == 0
    router = json.loads((tmp_path / "s" / "router.json5").read_text().split("\n", 1)[1])
    assert router["transport"]["link"]["tls"]["listen_certificate"] == "/m/router.pem"
    keys = {k for r in router["access_control"]["rules"] for k in r["key_exprs"]}
    assert keys and all(k.startswith("bpp/r1/") for k in keys)
    cert = x509.load_pem_x509_certificate((tmp_path / "s" / "router.pem").read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert sans.get_values_for_type(x509.DNSName) == ["router"]
    assert main([str(tmp_path / "c"), "--configs-only"]) == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == sorted(
        f"{n}.json5" for n in ("router", "router-client", *ROLES)
    )
    for bad in ("0s", "-1d", "soon", "3w"):
        assert main([str(tmp_path / "d"), f"--lifetime={bad}"]) == 2
        assert "lifetime" in capsys.readouterr().err


def test_launch_specs_give_each_role_its_files(files):
    from services.launch import build_specs

    router, learner, actors = build_specs(
        "c.yaml", [], actors=2, eval_actor=True, router="tcp/127.0.0.1:7999", secure=files
    )
    assert router.argv[-4:] == ("--listen", "tls/127.0.0.1:7999", "--zenoh-config",
                                str(files.router_config))  # fmt: skip
    for spec, role in [(learner, "learner"), *((a, "actor") for a in actors)]:
        argv = " ".join(spec.argv)
        assert 'transport.connect=["tls/127.0.0.1:7999"]' in argv
        assert f"transport.zenoh_config={json.dumps(str(files.client_config(role)))}" in argv
        assert f"transport.credentials_file={json.dumps(str(files.credentials_file(role)))}" in argv
    _, plain, _ = build_specs("c.yaml", [], actors=1)
    assert "zenoh_config" not in " ".join(plain.argv) and "tcp/" in " ".join(plain.argv)


# ---- who may connect ------------------------------------------------------------------------
def test_the_roles_connect_over_tls(router, files):
    for role in ROLES:
        session = open_zenoh(role_config(router, files, role), deadline_s=10)
        assert session.info.routers_zid()  # the TLS link to the router is up
        session.close()


@pytest.mark.parametrize(
    "who", ["no TLS config", "no credentials", "wrong password", "another run's CA"]
)
def test_strangers_cannot_connect(router, files, stranger_files, who):
    if who == "no TLS config":
        config = TransportConfig(connect=[router], credentials_file=files.credentials_file("actor"))
    elif who == "no credentials":
        config = TransportConfig(connect=[router], zenoh_config=files.client_config("actor"))
    elif who == "wrong password":
        config = role_config(router, files, "actor", stranger_files.credentials_file("actor"))
    else:  # another run's certificate, with this run's password
        config = role_config(router, stranger_files, "actor", files.credentials_file("actor"))
    with pytest.raises(ConnectionError, match="no Zenoh router"):
        open_zenoh(config, deadline_s=1.5)


def test_bad_credentials_fail_at_once_not_as_a_missing_router(router, files, tmp_path):
    start = time.monotonic()
    absent = TransportConfig(connect=[router], credentials_file=tmp_path / "absent")
    with pytest.raises(ValueError, match="credentials_file"):
        open_zenoh(absent, deadline_s=30)
    half = tmp_path / "half.json5"  # a username without a password: Zenoh refuses the config
    half.write_text('{"transport": {"auth": {"usrpwd": {"user": "actor"}}}}')
    with pytest.raises(zenoh.ZError):
        open_zenoh(TransportConfig(connect=[router], zenoh_config=half), deadline_s=30)
    assert time.monotonic() - start < 5


# ---- what each role may do -------------------------------------------------------------------
def test_access_control_per_role(router, files):
    def join(role: str) -> ZenohTransport:
        return ZenohTransport.open(RUN, role_config(router, files, role), deadline_s=10)

    learner, actor, other_actor, dashboard = (
        join(r) for r in ("learner", "actor", "actor", "dashboard")
    )
    try:
        transitions, weights, seen = (
            [],
            [],
            {"transitions": [], "metrics": [], "weights": [], "probe": []},
        )
        acks: list[tuple[str, bytes]] = []
        learner.subscribe("transitions", lambda src, p: transitions.append(p))
        other_actor.subscribe_weights(weights.append)
        other_actor.subscribe("acks", lambda src, p: acks.append((src, p)), source="actor1")
        dashboard.subscribe("transitions", lambda src, p: seen["transitions"].append(p))
        dashboard.subscribe("metrics", lambda src, p: seen["metrics"].append((src, p)))
        dashboard.subscribe_weights(seen["weights"].append)
        dashboard.subscribe("probe", lambda src, p: seen["probe"].append(p))
        time.sleep(0.5)  # the subscriptions reach the router

        # An actor's weights are dropped at the router, and its queryable never answers.
        actor.publish_weights(b"forged by an actor")
        assert other_actor.fetch_weights(timeout_s=1.0) is None
        learner.publish_weights(b"genuine")
        # Actors may not speak for the learner; the dashboard may not publish at all.
        actor.put("metrics", "learner", b"forged learner metrics")
        actor.put("acks", "actor1", b"forged ack")
        learner.put("acks", "actor1", b"genuine ack")
        actor.put("probe", "learner", b"forged probe")
        learner.put("probe", "learner", b"probe")
        dashboard.put("transitions", "actor0", b"forged by the dashboard")
        dashboard.put("metrics", "dashboard", b"dashboard metrics")
        actor.put("transitions", "actor0", b"real")
        actor.put("metrics", "actor0", b"actor metrics")
        learner.put("metrics", "learner", b"learner metrics")

        assert wait_until(lambda: transitions and weights and len(seen["metrics"]) >= 2)
        time.sleep(0.3)  # anything forged would have arrived by now
        assert transitions == [b"real"]
        assert weights == [b"genuine"]
        assert acks == [("actor1", b"genuine ack")]  # each actor's own ack, from the learner
        assert other_actor.fetch_weights(timeout_s=2.0) == b"genuine"
        assert dashboard.fetch_weights(timeout_s=2.0) == b"genuine"
        assert seen["weights"] == [b"genuine"]
        assert seen["probe"] == [b"probe"]
        assert sorted(seen["metrics"]) == [
            ("actor0", b"actor metrics"),
            ("dashboard", b"dashboard metrics"),  # its own, delivered locally only
            ("learner", b"learner metrics"),
        ]
        # The dashboard's own subscriber sees its own put (local); the learner did not.
        assert sorted(seen["transitions"]) == [b"forged by the dashboard", b"real"]
    finally:
        for t in (dashboard, other_actor, actor, learner):
            t.close()


# ---- bpp launch --secure -----------------------------------------------------------------
@pytest.mark.slow
def test_secure_launch_trains(tmp_path, free_port):
    net = {"encoder": "pointnet", "pointnet": {"conv_widths": [8], "head_widths": [8],
           "features_dim": 8}, "hidden": [8]}  # fmt: skip
    config = {
        "run_id": "secure-run",
        "seed": 1,
        "env": {"num_envs": 4, "wahba": {"n_matches": 8}},
        "algo": "sac",
        "head": {"kind": "bpp_rotation"},
        "sac": {"buffer_size": 2000, "batch_size": 16, "learning_starts": 64, "net": net},
        "total_steps": 400,
        "eval_every": 0,
        "eval_episodes": 10,
        "log_every": 100,
        "output_dir": str(tmp_path / "runs"),
        "actor": {"steps_per_batch": 4, "max_unconsumed": 2},
        "learner": {"metrics_every_s": 0.5},
    }
    path = tmp_path / "c.yaml"
    path.write_text(json.dumps(config))
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    args = ["launch", "--secure", "--actors", "1", "--config", str(path),
            "--router", f"tcp/127.0.0.1:{free_port}"]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        start_new_session=True,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "done: 400 env steps" in proc.stdout
    secure = tmp_path / "runs" / ".secure" / "secure-run"
    assert f"access control of this run in {secure}" in proc.stdout
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in secure.iterdir())
    records = [json.loads(line) for line in (tmp_path / "runs" / "secure-run" / "metrics.jsonl")
               .read_text().splitlines()]  # fmt: skip
    train = [r for r in records if r["kind"] == "train"][-1]
    assert train["step"] == 400 and train["version"] > 0
    assert train["rejected_total"] == 0 and train["lost/gaps"] == 0
    # The launch's dashboard joined with the dashboard's credentials, which the ACL lets listen.
    assert "[dashboard] " in proc.stdout and "dashboard: closed" in proc.stdout
    assert (tmp_path / "runs" / "secure-run" / "dashboard.rrd").stat().st_size > 0


class _SecureMetrics:
    """The latest metrics frame of each source of run ``run_id``, read over TLS as the
    dashboard role of the secrets in ``files``."""

    def __init__(self, endpoint: str, files: SecureFiles, run_id: str) -> None:
        from services.wire import decode_metrics

        self.latest: dict[str, dict[str, float]] = {}
        self.session = open_zenoh(role_config(endpoint, files, "dashboard"), deadline_s=30)

        def on_metrics(sample) -> None:
            source = str(sample.key_expr).rsplit("/", 1)[1]
            report = decode_metrics(sample.payload.to_bytes(), run_id, source=source)
            self.latest[source] = dict(report.values)  # one writer: zenoh's callback thread

        self.subscriber = self.session.declare_subscriber(f"bpp/{run_id}/metrics/*", on_metrics)

    def get(self, source: str, key: str) -> float:
        return self.latest.get(source, {}).get(key, 0.0)

    def close(self) -> None:
        self.subscriber.undeclare()
        self.session.close()


@pytest.mark.slow
def test_secure_launch_actor_drops_and_counts_batches_while_the_learner_is_down(
    tmp_path, free_port
):
    """Under the ACL an actor watches ``alive/**`` like every role: when the learner's session
    goes (SIGSTOP: the router drops it at the end of its lease), the actor of a
    ``bpp launch --secure`` says so, drops its batches and counts them in
    ``dropped/no_learner``, and sends again once the learner is back."""
    import datetime
    import re
    import signal

    from service_procs import write_config

    run_id = "secure-no-learner"
    path = write_config(
        tmp_path / "c.json", run_id, tmp_path / "runs", total_steps=10_000_000,
        dashboard={"record": False},
    )  # fmt: skip
    endpoint = f"tcp/127.0.0.1:{free_port}"
    log_path = tmp_path / "launch.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    args = ["launch", "--secure", "--actors", "1", "--config", str(path), "--router", endpoint,
            "--cert-lifetime", "2h"]  # fmt: skip
    with open(log_path, "w") as log:
        launcher = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    groups = [launcher.pid]  # the launcher's group, then each child's (logged with its pid)
    watch = None

    def log_text() -> str:
        return log_path.read_text()

    def until(predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert launcher.poll() is None, f"launch exited:\n{log_text()[-4000:]}"
            tail = log_text()[-4000:]
            assert time.monotonic() < deadline, f"timed out waiting for {what}:\n{tail}"
            time.sleep(0.1)

    try:
        until(lambda: "actor0: acting with weights" in log_text(), 150, "the actor to act")
        pids = {m[0]: int(m[1]) for m in re.findall(r"started (\w+) \(pid (\d+)\)", log_text())}
        groups += list(pids.values())
        files = SecureFiles(tmp_path / "runs" / ".secure" / run_id)
        ca = x509.load_pem_x509_certificate(files.ca.read_bytes())
        assert ca.not_valid_after_utc - ca.not_valid_before_utc == datetime.timedelta(
            hours=2, minutes=5
        )  # --cert-lifetime, from five minutes back
        watch = _SecureMetrics(f"tls/127.0.0.1:{free_port}", files, run_id)
        until(lambda: "actor0" in watch.latest, 30, "the actor's metrics")
        assert watch.get("actor0", "dropped/no_learner") == 0

        os.killpg(pids["learner"], signal.SIGSTOP)  # hung: the router drops it after its lease
        try:
            until(lambda: "is gone; dropping batches" in log_text(), 60, "the actor to notice")
            until(lambda: watch.get("actor0", "dropped/no_learner") > 0, 30, "counted drops")
        finally:
            os.killpg(pids["learner"], signal.SIGCONT)
        until(lambda: "is back; sending again" in log_text(), 60, "the learner to be back")

        os.kill(launcher.pid, signal.SIGTERM)
        assert launcher.wait(60) == 0, log_text()[-4000:]
        assert "stop requested; shutting down" in log_text()
    finally:
        if watch is not None:
            watch.close()
        for group in groups:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(group, signal.SIGKILL)
        if launcher.poll() is None:
            launcher.wait(10)


# ---- each role checks its own health ------------------------------------------------------
def test_each_role_checks_its_health_with_its_own_files_only(router, files):
    """A container holds only its own role's files (compose.secure.yaml, deploy/k8s/secure),
    so each `bpp health` logs in as that role: the learner's reads its own metrics, the
    actor's queries the actors' tokens, the router's logs in as the router (which the ACL
    lets do nothing else)."""
    import threading

    from services.config import RunConfig
    from services.health import check_health
    from services.messages import MetricsReport
    from services.wire import encode_metrics

    def join(role: str) -> ZenohTransport:
        return ZenohTransport.open(RUN, role_config(router, files, role), deadline_s=10)

    def check(role: str, as_: str, actor: str | None = None):
        config = RunConfig(run_id=RUN, transport=role_config(router, files, as_))
        return check_health(config, role, actor, timeout_s=3.0)

    learner, actor = join("learner"), join("actor")
    stop = threading.Event()

    def beat() -> None:  # the learner's main loop: a metrics frame every 0.2 s
        step = 0
        while not stop.wait(0.2):
            report = MetricsReport("learner", step, time.time(), {"n_updates": 7.0})
            learner.put("metrics", "learner", encode_metrics(report, RUN))
            step += 1

    beater = threading.Thread(target=beat, daemon=True)
    try:
        learner.declare_alive("learner", "learner0")
        actor.declare_alive("actor", "actor3")
        beater.start()
        report = check("learner", "learner")
        assert report.healthy, report.detail
        assert report.detail.startswith("learner0 runs: step ") and "7 updates" in report.detail
        assert check("actor", "actor", "actor3").healthy
        gone = check("actor", "actor", "actor4")
        assert not gone.healthy and gone.detail.endswith("actor4 is not alive")
        assert check("router", "router").healthy
        assert check("dashboard", "dashboard").healthy
        # The router's own login may do nothing else: it sees no token and no metrics.
        assert not check("learner", "router").healthy
    finally:
        stop.set()
        if beater.is_alive():
            beater.join(5)
        actor.close()
        learner.close()


# ---- certificate lifetime -----------------------------------------------------------------
def _expired_set(directory: Path, lifetime_s: float = 2.0) -> SecureFiles:
    """A run's files whose certificates expire ``lifetime_s`` after they are made; returns
    once they have."""
    import datetime

    made = write_secrets(directory, RUN, lifetime=datetime.timedelta(seconds=lifetime_s))
    _wait_until_expired(made)
    return made


def _wait_until_expired(files: SecureFiles) -> None:
    import datetime

    expiry = x509.load_pem_x509_certificate(files.ca.read_bytes()).not_valid_after_utc
    # TLS compares whole seconds, the last one included.
    while datetime.datetime.now(datetime.UTC) <= expiry + datetime.timedelta(seconds=1.1):
        time.sleep(0.1)


def _when(path: Path) -> str:
    from services.certificates import utc_text

    return utc_text(x509.load_pem_x509_certificate(path.read_bytes()).not_valid_after_utc)


def _router_on(files: SecureFiles, port: int):
    config = TransportConfig(zenoh_config=files.router_config)
    return zenoh.open(make_zenoh_config(config, mode="router", listen=[f"tls/127.0.0.1:{port}"]))


def test_expired_certificates_are_named_by_the_connect_error_and_by_bpp_health(tmp_path, free_port):
    from service_procs import write_config

    from services.certificates import CertificateError

    old = _expired_set(tmp_path / "old")
    endpoint = f"tls/127.0.0.1:{free_port}"
    session = _router_on(old, free_port)  # a router serving an expired certificate
    try:
        with pytest.raises(CertificateError) as caught:
            open_zenoh(role_config(endpoint, old, "actor"), deadline_s=1.5)
        message = str(caught.value)
        assert message.startswith("certificate expired: ")
        assert "no Zenoh router" not in message
        when = _when(old.certificate("actor"))
        assert f"the client certificate {old.certificate('actor')} (actor) expired at {when}" in (
            message
        )
        assert f"the CA certificate {old.ca} (bpp run CA) expired at {when}" in message
        assert f"the router's certificate at {endpoint} (router) expired at {when}" in message
        assert "docs/security.md" in message

        # bpp health (the router's own check, as in compose.secure.yaml) says the same.
        config = write_config(tmp_path / "c.json", RUN, tmp_path / "runs")
        result = subprocess.run(
            [sys.executable, "-m", "services.cli", "health", "--role", "router",
             "--config", str(config), "--timeout", "2",
             "--set", f'transport.connect=["{endpoint}"]',
             "--set", f"transport.zenoh_config={old.client_config('router')}",
             "--set", f"transport.credentials_file={old.credentials_file('router')}"],
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True,
            text=True, timeout=60,
        )  # fmt: skip
        assert result.returncode == 1, result.stdout + result.stderr
        line = result.stdout.strip()
        assert line.startswith("unhealthy: certificate expired: "), line
        assert f"the client certificate {old.certificate('router')} (router) expired at " in line
        assert "router not reached" not in line
    finally:
        session.close()


def test_sessions_opened_before_expiry_keep_working_and_new_ones_fail(tmp_path, free_port):
    """What docs/security.md says of expiry: a run goes on past it; its next connect fails."""
    import datetime

    from services.certificates import CertificateError

    made = write_secrets(tmp_path / "s", RUN, lifetime=datetime.timedelta(seconds=4))
    endpoint = f"tls/127.0.0.1:{free_port}"
    router = _router_on(made, free_port)
    learner = dashboard = None
    try:
        learner = ZenohTransport.open(RUN, role_config(endpoint, made, "learner"), deadline_s=5)
        dashboard = ZenohTransport.open(RUN, role_config(endpoint, made, "dashboard"), 5)
        seen: list[bytes] = []
        dashboard.subscribe("metrics", lambda source, payload: seen.append(payload))
        time.sleep(0.5)
        learner.put("metrics", "learner", b"before")
        assert wait_until(lambda: seen == [b"before"])
        _wait_until_expired(made)
        learner.put("metrics", "learner", b"after")
        assert wait_until(lambda: seen == [b"before", b"after"])
        with pytest.raises(CertificateError, match=r"^certificate expired: "):
            open_zenoh(role_config(endpoint, made, "actor"), deadline_s=1.0)
    finally:
        for t in (dashboard, learner):
            if t is not None:
                t.close()
        router.close()


def test_the_error_names_only_the_certificate_that_expired(tmp_path, free_port, files):
    """A client whose own certificate expired, and a router whose certificate expired: each
    message names that one certificate, not the ones still valid."""
    from services.certificates import CertificateError

    old = _expired_set(tmp_path / "old")
    endpoint = f"tls/127.0.0.1:{free_port}"
    # This run's CA, with an expired client certificate and key.
    mixed = tmp_path / "mixed.json5"
    expired = old.certificate("actor")
    tls = {"root_ca_certificate": str(files.ca), "connect_certificate": str(expired),
           "connect_private_key": str(expired.with_suffix(".key")),
           "enable_mtls": True}  # fmt: skip
    mixed.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    own_expired = TransportConfig(
        connect=[endpoint], zenoh_config=mixed, credentials_file=files.credentials_file("actor")
    )
    session = _router_on(files, free_port)  # valid certificates
    try:
        with pytest.raises(CertificateError) as caught:
            open_zenoh(own_expired, deadline_s=1.5)
        message = str(caught.value)
        assert message.startswith("certificate expired: the client certificate ")
        assert str(old.certificate("actor")) in message
        assert "CA certificate" not in message and "router's certificate" not in message
    finally:
        session.close()

    session = _router_on(old, free_port)  # the router's certificate expired; the client's not
    try:
        with pytest.raises(CertificateError) as caught:
            open_zenoh(role_config(endpoint, files, "actor"), deadline_s=1.5)
        message = str(caught.value)
        assert message.startswith(f"certificate expired: the router's certificate at {endpoint}")
        assert "client certificate" not in message and "CA certificate" not in message
    finally:
        session.close()


def test_valid_certificates_never_read_as_expired(router, files):
    """The check does not blame certificates that are valid: no router at the endpoint is
    still "no Zenoh router" (and a router that refuses the credentials too:
    test_strangers_cannot_connect)."""
    from conftest import pick_free_port

    from services.certificates import certificate_error, client_certificates

    assert certificate_error(role_config(router, files, "actor")) is None
    seen = {c.label.split(" ")[1] for c in client_certificates(role_config(router, files, "actor"))}
    assert seen == {"CA", "client", "router's"}  # it did look at all three
    nobody = role_config(f"tls/127.0.0.1:{pick_free_port()}", files, "actor")
    with pytest.raises(ConnectionError, match="no Zenoh router"):
        open_zenoh(nobody, deadline_s=1.0)


def test_a_healthy_check_names_a_certificate_that_expires_soon(tmp_path):
    import datetime

    from conftest import pick_free_port

    from services.config import RunConfig
    from services.health import check_health

    soon = write_secrets(tmp_path / "soon", RUN, lifetime=datetime.timedelta(days=2))
    later = write_secrets(tmp_path / "later", RUN)  # 30 days
    for made, note in ((soon, True), (later, False)):
        port = pick_free_port()
        session = _router_on(made, port)
        try:
            endpoint = f"tls/127.0.0.1:{port}"
            config = RunConfig(run_id=RUN, transport=role_config(endpoint, made, "dashboard"))
            report = check_health(config, "dashboard", timeout_s=5.0)
        finally:
            session.close()
        assert report.healthy, report.detail
        expected = (
            f"; the client certificate {made.certificate('dashboard')} (dashboard) expires at "
            f"{_when(made.certificate('dashboard'))}, in 2.0 days"
        )
        assert (expected in report.detail) is note, report.detail


def test_renew_before_keeps_a_valid_set_and_replaces_an_expiring_one(tmp_path, capsys):
    from services.secure import main

    d = tmp_path / "s"
    args = [str(d), "--per-role", "--host", "router", "--renew-before", "7d"]
    assert main(args) == 0  # nothing there yet: a new set
    assert "making new secrets" in capsys.readouterr().out
    ca = (d / "router" / "ca.pem").read_bytes()
    assert main(args) == 0
    assert "kept the secrets" in capsys.readouterr().out
    assert (d / "router" / "ca.pem").read_bytes() == ca
    (d / "actor" / "actor.key").unlink()  # incomplete: made anew
    assert main(args) == 0
    assert "are missing" in capsys.readouterr().out
    assert (d / "router" / "ca.pem").read_bytes() != ca
    ca = (d / "router" / "ca.pem").read_bytes()
    assert main([*args[:-1], "31d"]) == 0  # 30 days left is within 31: made anew
    assert "expires at" in capsys.readouterr().out
    assert (d / "router" / "ca.pem").read_bytes() != ca
    # Each identity's directory holds its own files only, all 0600 in 0700 directories.
    for identity in IDENTITIES:
        sub = d / identity
        assert stat.S_IMODE(sub.stat().st_mode) == 0o700
        assert sorted(p.name for p in sub.iterdir()) == sorted(identity_files(identity))
        assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in sub.iterdir())
