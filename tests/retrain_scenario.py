"""The scheduled-retrain scenario of tests/test_retrain_workflow.py, in two phases.

    python tests/retrain_scenario.py prepare ROOT    # network allowed: user, origin repo, venv cache
    unshare -n sh -c 'ip link set lo up; exec python tests/retrain_scenario.py scenario ROOT'

``prepare`` makes the runner user, the "team's" git repository (ROOT/team: this checkout
with a tiny params.yaml and a mesh set under meshsets/ tracked with ``dvc add``), pushed to a
bare repository that stands in for GitHub (ROOT/origin.git, the runner's to push to), and
fills the runner's actions/cache with the workflow's own venv, by running the workflow's first
steps (checkout, setup-python, cache, system packages, ``make setup``) for real; that is the
one phase that installs packages, so it runs outside the network namespace.

``scenario`` runs in a network namespace whose only interface is loopback: it starts moto's
S3 server on 127.0.0.1 with IAM access control, pushes the team's meshes, then runs the
workflow job (.ci/run_workflow.py) in fresh clones: first run, a second machine, a
learning-rate change, an added mesh, a gate baseline out of reach, wrong credentials and an
unreachable endpoint. ``gh`` is a stand-in on the runner's PATH that records its arguments
and the pull request's body. After each run the bare repository's refs are recorded; at the
end ``dvc artifacts get`` fetches the ``prod`` model and the first version from a fresh folder
(the remote from a config file, as a user would pass it) and ``scripts.model_registry`` reads
the tags back. Each run's report (step outcomes, logs, wall times), summary file and refs go
to ROOT/results.json for the test to check.
"""
from __future__ import annotations

import hashlib
import json
import os
import pwd
import socket
import subprocess
import sys
import time
from pathlib import Path

import trimesh
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))  # test_pipeline_e2e imports tests.dvc_stages, as pytest's rootdir gives it
from test_pipeline_e2e import TINY, _tiny_params, copy_repository  # noqa: E402

USER = "sacpose-ci"
BUCKET = "sacpose-team"
REMOTE = f"s3://{BUCKET}/cache"
MESH_SET = "meshsets/tiny"
SETUP_STEP = "Set up the venv"
# the team works as root on a repository the runner user owns (origin.git): trust it for these commands
GIT = ["git", "-c", "user.email=team@example.invalid", "-c", "user.name=team", "-c", "safe.directory=*"]
GH_STUB = """#!/usr/bin/env python3
# gh stand-in: records the call (and the body file) and answers with a pull request URL
import json, os, sys
args = sys.argv[1:]
body = args[args.index("--body-file") + 1] if "--body-file" in args else None
call = {"args": args, "gh_token_set": bool(os.environ.get("GH_TOKEN")), "cwd": os.getcwd(),
        "body": open(body).read() if body else None}
with open(os.environ.get("GH_STUB_LOG", "%s"), "a") as log:
    log.write(json.dumps(call) + "\\n")
print("https://github.example/team/sacpose/pull/1")
"""
# meshes from the team's folder instead of the procedural set; gate.* stays as in params.yaml;
# TINY's two epochs, every batch (any trained model ships: nothing here needs a good one); no extra
# mesh set to render and score (the stage still runs: test_pipeline_e2e.py checks what it makes)
TINY_RETRAIN = {**TINY, "meshes": {"source": MESH_SET, "categories": []},
                "split": {"test_categories": ["cone"], "val_fraction": 0.5},
                "train": {**TINY["train"], "max_steps": 0}, "evaluate": {"mesh_sets": []}}
# a baseline every model passes (mAE can only fall, Acc@30 only rise), and one none can
BASELINE_ANY = {"test": {"sacpose": {"pairs": 1, "mae_deg": 180.0, "median_deg": 180.0, "acc15": 0.0, "acc30": 0.0}}}
BASELINE_UNREACHABLE = {"test": {"sacpose": {"pairs": 1, "mae_deg": 0.0, "median_deg": 0.0, "acc15": 1.0,
                                             "acc30": 1.0}}}


def sh(command: list[str], cwd: Path | None = None, env: dict | None = None) -> str:
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return result.stdout + result.stderr


def dvc(origin: Path, *args: str, env: dict | None = None) -> str:
    return sh([sys.executable, "-m", "dvc", *args], cwd=origin, env={**os.environ, **(env or {})})


def commit(team: Path, message: str) -> None:
    """Commit the team's change and push it to the bare repository (the runner clones that)."""
    sh(GIT + ["add", "-A"], cwd=team)
    sh(GIT + ["commit", "-qm", message], cwd=team)
    sh(GIT + ["push", "-q", "origin", "main"], cwd=team)
    runner = pwd.getpwnam(USER)  # the objects root's push wrote: back to the repository's owner, as on GitHub
    sh(["chown", "-R", f"{runner.pw_uid}:{runner.pw_gid}", str(team.parent / "origin.git")])


FORMATS = ("obj", "ply", "glb")  # the team's objects by index: every format a folder of meshes may hold


def make_mesh(path: Path, category: str, index: int) -> None:
    makers = {"box": lambda i: trimesh.creation.box(extents=[1.0, 0.5 + 0.1 * i, 0.3]),
              "cone": lambda i: trimesh.creation.cone(radius=0.4, height=1.0 + 0.2 * i),
              "capsule": lambda i: trimesh.creation.capsule(height=1.0 + 0.3 * i, radius=0.3)}
    mesh = makers[category](index)
    mesh.visual.vertex_colors = (mesh.vertices - mesh.vertices.min(0)) / mesh.extents * 200 + 30
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)


# --- prepare (network for package registries) ------------------------------------------------

def ensure_user() -> pwd.struct_passwd:
    try:
        return pwd.getpwnam(USER)
    except KeyError:
        sh(["useradd", "--system", "--no-create-home", "--home-dir", "/nonexistent", "--shell", "/bin/bash", USER])
        return pwd.getpwnam(USER)


def make_origin(root: Path, user: pwd.struct_passwd) -> None:
    team, origin = root / "team", root / "origin.git"
    team.mkdir(parents=True)
    copy_repository(team)  # the checkout's files, committed in a new repository on branch main
    sh(GIT + ["branch", "-M", "main"], cwd=team)
    params = _tiny_params(yaml.safe_load((ROOT / "params.yaml").read_text()), TINY_RETRAIN)
    (team / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (team / "reference" / "baseline_eval.json").write_text(json.dumps(BASELINE_ANY))
    for category in ("box", "cone", "capsule"):
        for i in range(2):
            make_mesh(team / MESH_SET / category / f"{category}{i}.{FORMATS[i]}", category, i)
    dvc(team, "add", "-q", MESH_SET)
    sh(GIT + ["init", "-q", "--bare", "-b", "main", str(origin)])
    sh(GIT + ["remote", "add", "origin", str(origin)], cwd=team)
    commit(team, "tiny retrain config and the team's mesh set")  # and hands origin.git to the runner user
    tools = root / "runner" / "tools"  # what the hosted image preinstalls: gh
    tools.mkdir(parents=True)
    (tools / "gh").write_text(GH_STUB % (root / "runner" / "gh-calls.jsonl"))
    (tools / "gh").chmod(0o755)
    (root / "runner" / "gh-calls.jsonl").touch()
    os.chown(root / "runner" / "gh-calls.jsonl", user.pw_uid, user.pw_gid)


def runner_args(root: Path, name: str, secrets: dict) -> list[str]:
    run_dir = root / "runs" / name
    run_dir.mkdir(parents=True)
    secrets_file = run_dir / "secrets.env"
    secrets_file.write_text("".join(f"{k}={v}\n" for k, v in secrets.items()))
    return [sys.executable, str(ROOT / ".ci" / "run_workflow.py"), "--repo", str(root / "origin.git"),
            "--tools", str(root / "runner" / "tools"),
            "--workspace", str(root / "runner" / "work" / "sacpose" / "sacpose"), "--user", USER,
            "--secrets", str(secrets_file), "--summary", str(run_dir / "summary.md"),
            "--tool-cache", str(root / "runner" / "toolcache"), "--cache-dir", str(root / "runner" / "cache"),
            "--artifacts", str(run_dir / "artifacts"), "--report", str(run_dir / "report.json")]


def run_job(root: Path, name: str, secrets: dict, *extra: str) -> dict:
    start = time.monotonic()
    result = subprocess.run(runner_args(root, name, secrets) + list(extra), capture_output=True, text=True)
    run_dir = root / "runs" / name
    report = json.loads((run_dir / "report.json").read_text()) if (run_dir / "report.json").is_file() else {}
    summary = run_dir / "summary.md"
    return {"name": name, "exit": result.returncode, "wall_s": round(time.monotonic() - start, 2),
            "output": result.stdout + result.stderr, "report": report,
            "summary": summary.read_text() if summary.is_file() else "", "refs": refs(root / "origin.git"),
            "artifacts": str(run_dir / "artifacts")}


def refs(bare: Path) -> dict:
    """The bare repository's branches and tags: {refname: commit} (an annotated tag's commit)."""
    listed = sh(GIT + ["-C", str(bare), "for-each-ref", "--format=%(refname) %(objectname) %(*objectname)"])
    out = {}
    for line in listed.splitlines():
        name, commit, *peeled = line.split()
        out[name] = peeled[0] if peeled else commit
    return out


def prepare(root: Path) -> None:
    root.mkdir(parents=True, exist_ok=True)
    os.chmod(root, 0o755)  # the runner user reads the origin and the tool cache through it
    make_origin(root, ensure_user())
    seed = run_job(root, "seed", {}, "--until", SETUP_STEP)
    (root / "seed.json").write_text(json.dumps(seed, indent=1))
    if seed["exit"] != 0:
        raise SystemExit(f"seeding the venv cache failed:\n{seed['output'][-4000:]}")


# --- scenario (loopback only) ---------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_s3(root: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    log = (root / "moto.log").open("w")
    # IAM access control after the first 3 requests (the ones that create the team's user and key)
    server = subprocess.Popen([str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                              env={**os.environ, "INITIAL_NO_AUTH_ACTION_COUNT": "3"}, stdout=log,
                              stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return server, f"http://127.0.0.1:{port}"
        except OSError:
            if time.monotonic() > deadline or server.poll() is not None:
                raise RuntimeError(f"moto_server did not start: {(root / 'moto.log').read_text()}")
            time.sleep(0.2)


def team_credentials(endpoint: str) -> dict:
    import boto3
    anonymous = dict(endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id="bootstrap",
                     aws_secret_access_key="bootstrap")
    iam = boto3.client("iam", **anonymous)
    iam.create_user(UserName="retrain")
    policy = {"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Action": "s3:*", "Resource": "*"}]}
    iam.put_user_policy(UserName="retrain", PolicyName="dvc-remote", PolicyDocument=json.dumps(policy))
    key = iam.create_access_key(UserName="retrain")["AccessKey"]
    credentials = {"AWS_ACCESS_KEY_ID": key["AccessKeyId"], "AWS_SECRET_ACCESS_KEY": key["SecretAccessKey"]}
    boto3.client("s3", **{**anonymous, **{k.lower(): v for k, v in credentials.items()}}).create_bucket(Bucket=BUCKET)
    return credentials


def team_remote(team: Path, endpoint: str) -> None:
    """The team's own remote config (config.local, not committed), as a developer has it."""
    dvc(team, "remote", "add", "--local", "-d", "-f", "team", REMOTE)
    dvc(team, "remote", "modify", "--local", "team", "endpointurl", endpoint)
    dvc(team, "remote", "modify", "--local", "team", "region", "us-east-1")


def team_push(team: Path, credentials: dict) -> None:
    dvc(team, "push", f"{MESH_SET}.dvc", env={**credentials, "AWS_EC2_METADATA_DISABLED": "true"})


def set_train(team: Path, **values) -> None:
    params = yaml.safe_load((team / "params.yaml").read_text())
    params["train"].update(values)
    (team / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def fetch_model(root: Path, endpoint: str, credentials: dict, name: str, *selector: str) -> dict:
    """``dvc artifacts get`` from a fresh folder, the remote from a config file a user would pass."""
    where = root / "consumer" / name
    where.mkdir(parents=True)
    config = where / "remote.conf"
    config.write_text(f"[core]\n    remote = team\n['remote \"team\"']\n    url = {REMOTE}\n"
                      f"    endpointurl = {endpoint}\n    region = us-east-1\n")
    # the bare repository is the runner user's: trust it in the consumer's home (libgit2, which DVC
    # clones with, reads ~/.gitconfig, not GIT_CONFIG_GLOBAL)
    (where / ".gitconfig").write_text("[safe]\n\tdirectory = *\n")
    env = {**os.environ, **credentials, "AWS_EC2_METADATA_DISABLED": "true", "HOME": str(where)}
    env.pop("GIT_CONFIG_GLOBAL", None)
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "dvc", "artifacts", "get", str(root / "origin.git"), "sacpose",
                             *selector, "--config", str(config), "-o", "sacpose.pt"], cwd=where, env=env,
                            capture_output=True, text=True)
    model = where / "sacpose.pt"
    return {"exit": result.returncode, "output": result.stdout + result.stderr, "seconds": round(time.monotonic() - start, 2),
            "sha256": hashlib.sha256(model.read_bytes()).hexdigest() if model.is_file() else None}


def scenario(root: Path) -> None:
    team = root / "team"
    # the team's pushes run receive-pack in the runner user's bare repository, which -c does not reach
    trust = root / "team.gitconfig"
    trust.write_text("[safe]\n\tdirectory = *\n")
    os.environ["GIT_CONFIG_GLOBAL"] = str(trust)
    server, endpoint = start_s3(root)
    try:
        credentials = team_credentials(endpoint)
        team_remote(team, endpoint)
        team_push(team, credentials)
        secrets = {"DVC_REMOTE_URL": REMOTE, "DVC_REMOTE_ENDPOINT_URL": endpoint, "AWS_DEFAULT_REGION": "us-east-1",
                   "GITHUB_TOKEN": "ghs_stand-in", **credentials}
        runs = [run_job(root, "first", secrets), run_job(root, "second", secrets)]
        set_train(team, lr=0.01)
        commit(team, "train.lr: 0.01")
        runs.append(run_job(root, "lr", secrets))
        make_mesh(team / MESH_SET / "box" / f"box2.{FORMATS[2]}", "box", 2)
        dvc(team, "add", "-q", MESH_SET)
        team_push(team, credentials)
        commit(team, "team set: box2")
        runs.append(run_job(root, "mesh", secrets))
        (team / "reference" / "baseline_eval.json").write_text(json.dumps(BASELINE_UNREACHABLE))
        commit(team, "a baseline no model reaches")
        runs.append(run_job(root, "gate", secrets))
        runs.append(run_job(root, "wrong-credentials", {**secrets, "AWS_SECRET_ACCESS_KEY": "not-the-key"}))
        runs.append(run_job(root, "unreachable", {**secrets, "DVC_REMOTE_ENDPOINT_URL": f"http://127.0.0.1:{free_port()}"}))
        fetched = {"prod": fetch_model(root, endpoint, credentials, "prod", "--stage", "prod"),
                   "v1.0.0": fetch_model(root, endpoint, credentials, "v1.0.0", "--rev", "v1.0.0")}
    finally:
        server.terminate()
        server.wait(timeout=30)
    registry = subprocess.run([sys.executable, "-m", "scripts.model_registry", "--repo", str(root / "origin.git")],
                              cwd=ROOT, capture_output=True, text=True,
                              env={**os.environ, "GIT_CONFIG_GLOBAL": str(root / "team.gitconfig")})
    gh_calls = [json.loads(line) for line in (root / "runner" / "gh-calls.jsonl").read_text().splitlines()]
    interfaces = sh(["ip", "-o", "link", "show"])
    (root / "results.json").write_text(json.dumps({
        "runs": runs, "interfaces": interfaces, "fetched": fetched, "gh_calls": gh_calls,
        "registry": {"exit": registry.returncode, "output": registry.stdout + registry.stderr},
        "bare": str(root / "origin.git")}, indent=1))


if __name__ == "__main__":
    phase, where = sys.argv[1], Path(sys.argv[2])
    {"prepare": prepare, "scenario": scenario}[phase](where)
