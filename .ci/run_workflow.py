"""Run one job of a GitHub Actions workflow on this machine, the way a hosted runner would.

    python .ci/run_workflow.py --repo ORIGIN --workspace DIR --user NAME [--secrets FILE] ...

It reads the workflow YAML and executes the job's steps in order: every ``run:`` step as
written, with the job's ``env``, ``${{ }}`` expressions and the simple ``if:`` conditions
(``always()``, ``success()``, ``failure()``, ``==`` / ``!=`` on ``env.*`` and string literals),
in ``bash --noprofile --norc -eo pipefail`` as the given non-root user. A one-line step
``sudo CMD`` runs CMD as root with sudo's reset environment (PATH = Debian's secure_path),
as the hosted runner's passwordless sudo does; root runs nothing else. The ``uses:`` steps
are stood in for by what they do:

- ``actions/checkout``: a fresh ``git clone`` of ``--repo`` into the workspace, which is
  emptied first (the workspace path stays the same between runs, as on a hosted runner);
- ``actions/setup-python``: this machine's ``pythonX.Y`` linked into ``--tool-cache`` and put
  first on PATH;
- ``actions/cache``: a hard-linked copy of ``path`` from ``--cache-dir/KEY`` when the key is
  there; when it was not, the path is saved there after a successful job (its post step);
- ``actions/upload-artifact``: a copy of the paths into ``--artifacts/NAME``.

What the hosted image preinstalls (the ``gh`` CLI) comes from ``--tools``, a folder put on PATH
after the setup-* folders; ``${{ github.token }}`` is the ``GITHUB_TOKEN`` secret, when given.

Each run gets a fresh HOME, RUNNER_TEMP and DVC site cache, and ``GITHUB_STEP_SUMMARY``
points at ``--summary``. Every step's output is streamed and written with its outcome and
wall time to ``--report`` (JSON). Exit status: 0 when the job succeeded, 1 when it failed,
2 when the workflow uses something this runner cannot stand in for.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import pwd
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

SECURE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"  # Debian's sudoers default
EXPRESSION = re.compile(r"\$\{\{\s*(.*?)\s*\}\}")
COMPARISON = re.compile(r"^(.+?)\s*(==|!=)\s*(.+)$")


class Unsupported(ValueError):
    """Something in the workflow this runner cannot stand in for."""


@dataclass
class Runner:
    repo: str
    workspace: Path
    user: pwd.struct_passwd
    secrets: dict
    summary: Path
    tool_cache: Path
    cache_dir: Path
    artifacts: Path
    env: dict = field(default_factory=dict)    # the job's env, evaluated
    path_prefix: list = field(default_factory=list)  # what setup-* steps add to PATH
    post_steps: list = field(default_factory=list)
    failed: bool = False
    default_branch: str = "main"
    tools: Path | None = None  # programs the runner image has preinstalled (gh), after setup-* on PATH

    # --- expressions ---------------------------------------------------------------------

    def value(self, expr: str) -> str:
        expr = expr.strip()
        if expr[:1] == "'" and expr[-1:] == "'":
            return expr[1:-1].replace("''", "'")
        contexts = {"secrets": self.secrets, "env": self.env,
                    "runner": {"os": "Linux", "temp": str(self.temp)},
                    "github": {"workspace": str(self.workspace), "token": self.secrets.get("GITHUB_TOKEN", ""),
                               "event": {"repository": {"default_branch": self.default_branch}}}}
        call = re.match(r"^hashFiles\((.*)\)$", expr)
        if call:
            return self.hash_files([self.value(a) for a in call.group(1).split(",")])
        head, _, rest = expr.partition(".")
        if head not in contexts or not rest:
            raise Unsupported(f"expression '{expr}'")
        node = contexts[head]
        for part in rest.split("."):
            if not isinstance(node, dict) or part not in node:
                if head in ("secrets", "env"):
                    return ""  # an unset secret or variable is the empty string, as on GitHub
                raise Unsupported(f"expression '{expr}'")
            node = node[part]
        if isinstance(node, dict):
            raise Unsupported(f"expression '{expr}' (an object)")
        return str(node)

    def substitute(self, text: str) -> str:
        return EXPRESSION.sub(lambda m: self.value(m.group(1)), text)

    def condition(self, text) -> bool:
        expr = EXPRESSION.sub(lambda m: m.group(1), str(text or "success()")).strip()
        status = {"always()": True, "success()": not self.failed, "failure()": self.failed,
                  "cancelled()": False}
        if expr in status:
            return status[expr]
        match = COMPARISON.match(expr)
        if not match:
            raise Unsupported(f"if: '{expr}'")
        equal = self.value(match.group(1)) == self.value(match.group(3))
        # like GitHub, an expression without a status function implies success()
        return not self.failed and (equal if match.group(2) == "==" else not equal)

    def hash_files(self, patterns: list[str]) -> str:
        files = sorted({f for p in patterns for f in glob.glob(str(self.workspace / p), recursive=True)
                        if os.path.isfile(f)})
        if not files:
            return ""
        digest = hashlib.sha256()
        for name in files:
            digest.update(hashlib.sha256(Path(name).read_bytes()).digest())
        return digest.hexdigest()

    # --- processes -----------------------------------------------------------------------

    @property
    def temp(self) -> Path:
        return self.workspace.parent / "_temp"

    @property
    def home(self) -> Path:
        return self.workspace.parent / "_home"

    def base_env(self) -> dict:
        path = os.pathsep.join([*self.path_prefix, *([str(self.tools)] if self.tools else []), SECURE_PATH])
        env = {"PATH": path, "HOME": str(self.home), "USER": self.user.pw_name, "LANG": "C.UTF-8",
               "CI": "true", "GITHUB_ACTIONS": "true", "GITHUB_WORKSPACE": str(self.workspace),
               "GITHUB_STEP_SUMMARY": str(self.summary), "RUNNER_OS": "Linux", "RUNNER_TEMP": str(self.temp),
               # a fresh machine: no DVC state left from another run (DVC keeps it in /var/tmp by default)
               "DVC_SITE_CACHE_DIR": str(self.temp / "dvc-site-cache")}
        return {**env, **self.env}

    def as_user(self, command: list[str], env: dict, cwd: Path, timeout: float | None = None,
                capture: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(command, env=env, cwd=cwd, user=self.user.pw_uid, group=self.user.pw_gid,
                              extra_groups=[], text=True, timeout=timeout,
                              stdout=subprocess.PIPE if capture else None, stderr=subprocess.STDOUT)

    def run_script(self, script: str, step_env: dict, timeout: float) -> tuple[int, str]:
        script = self.substitute(script)
        lines = [line for line in script.strip().splitlines() if line.strip()]
        env = {**self.base_env(), **{k: self.substitute(str(v)) for k, v in step_env.items()}}
        if any(re.match(r"^\s*sudo\b", line) for line in lines):
            if len(lines) != 1:
                raise Unsupported("sudo only as a one-line step")
            command = shlex.split(lines[0])[1:]
            # sudo's env_reset: root gets a clean environment with the secure_path
            root_env = {"PATH": SECURE_PATH, "HOME": "/root", "LANG": "C.UTF-8", "USER": "root"}
            result = subprocess.run(command, env=root_env, cwd=self.workspace, text=True, timeout=timeout,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            return result.returncode, result.stdout
        script_file = self.temp / f"step-{time.monotonic_ns()}.sh"
        script_file.write_text(script)
        os.chown(script_file, self.user.pw_uid, self.user.pw_gid)
        result = self.as_user(["bash", "--noprofile", "--norc", "-eo", "pipefail", str(script_file)], env,
                              self.workspace, timeout)
        return result.returncode, result.stdout

    # --- uses: stand-ins -------------------------------------------------------------------

    def checkout(self, with_: dict) -> tuple[int, str]:
        depth = int(with_.get("fetch-depth", 1))
        for child in self.workspace.iterdir():
            shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
        source = self.repo if depth == 0 else f"file://{os.path.abspath(self.repo)}"
        # the repository belongs to another user: trust it for this clone only (git reads
        # safe.directory from global config alone, hence a config file of the clone's own)
        trust = self.temp / "checkout.gitconfig"
        trust.write_text(f"[safe]\n\tdirectory = {os.path.abspath(self.repo)}/.git\n"
                         f"\tdirectory = {os.path.abspath(self.repo)}\n")
        command = ["git", "clone", "-q", *([] if depth == 0 else [f"--depth={depth}"]), source, "."]
        result = self.as_user(command, {**self.base_env(), "GIT_CONFIG_GLOBAL": str(trust)}, self.workspace)
        return result.returncode, result.stdout

    def setup_python(self, with_: dict) -> tuple[int, str]:
        version = str(with_["python-version"])
        found = next((p for p in (f"/usr/local/bin/python{version}", f"/usr/bin/python{version}")
                      if os.access(p, os.X_OK)), None)
        if found is None:
            return 1, f"no python{version} in /usr/local/bin or /usr/bin on this machine\n"
        bin_dir = self.tool_cache / "Python" / version / "bin"
        bin_dir.mkdir(parents=True, exist_ok=True)
        for name in ("python", "python3", f"python{version}"):
            link = bin_dir / name
            if not link.is_symlink():
                link.symlink_to(found)
        self.path_prefix.insert(0, str(bin_dir))
        return 0, f"python{version}: {found} (as {bin_dir})\n"

    def cache(self, with_: dict) -> tuple[int, str]:
        key = self.substitute(str(with_["key"]))
        if not key or key.endswith("-"):
            raise Unsupported(f"cache key '{key}' (hashFiles matched nothing?)")
        path = self.workspace / with_["path"]
        stored = self.cache_dir / key
        if stored.is_dir():
            result = self.as_user(["cp", "-al", str(stored), str(path)], self.base_env(), self.workspace)
            return result.returncode, f"cache hit: {key}\n{result.stdout}"
        self.post_steps.append(("save cache", lambda: self.save_cache(path, stored)))
        return 0, f"cache miss: {key}\n"

    def save_cache(self, path: Path, stored: Path) -> tuple[int, str]:
        if self.failed:
            return 0, "job failed: cache not saved\n"
        partial = stored.with_name(stored.name + ".partial")
        result = self.as_user(["cp", "-al", str(path), str(partial)], self.base_env(), self.workspace)
        if result.returncode == 0:
            os.replace(partial, stored)
        return result.returncode, f"cache saved: {stored.name}\n{result.stdout}"

    def upload_artifact(self, with_: dict) -> tuple[int, str]:
        dest = self.artifacts / with_.get("name", "artifact")
        copied = []
        for pattern in str(with_["path"]).split():
            source = self.workspace / pattern
            if source.is_dir():
                shutil.copytree(source, dest / pattern, dirs_exist_ok=True)
            elif source.is_file():
                (dest / pattern).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, dest / pattern)
            else:
                continue
            copied.append(pattern)
        return 0, f"artifact {dest.name}: {', '.join(copied) or 'nothing'}\n"

    def uses(self, action: str, with_: dict) -> tuple[int, str]:
        name = action.split("@")[0]
        stand_ins = {"actions/checkout": self.checkout, "actions/setup-python": self.setup_python,
                     "actions/cache": self.cache, "actions/upload-artifact": self.upload_artifact}
        if name not in stand_ins:
            raise Unsupported(f"uses: {action}")
        return stand_ins[name]({k: self.substitute(str(v)) for k, v in (with_ or {}).items()})


def step_name(step: dict) -> str:
    return step.get("name") or (f"uses {step['uses']}" if "uses" in step else step["run"].splitlines()[0])


def run_job(runner: Runner, job: dict, until: str | None, deadline: float) -> list[dict]:
    runner.env = {k: runner.substitute(str(v)) for k, v in (job.get("env") or {}).items()}
    report = []
    for step in job["steps"]:
        name = step_name(step)
        if not runner.condition(step.get("if")):
            report.append({"name": name, "outcome": "skipped", "seconds": 0.0, "log": ""})
            print(f"--- {name}: skipped", flush=True)
            continue
        print(f"--- {name}", flush=True)
        start = time.monotonic()
        try:
            if "uses" in step:
                code, log = runner.uses(step["uses"], step.get("with"))
            else:
                code, log = runner.run_script(step["run"], step.get("env") or {}, max(1.0, deadline - start))
        except subprocess.TimeoutExpired:
            code, log = 124, f"step ran past the job's timeout-minutes\n"
        seconds = time.monotonic() - start
        print(log, end="", flush=True)
        outcome = "success" if code == 0 else "failure"
        runner.failed = runner.failed or code != 0
        report.append({"name": name, "outcome": outcome, "seconds": round(seconds, 2), "log": log})
        print(f"--- {name}: {outcome} ({seconds:.1f} s)", flush=True)
        if until and name == until:
            break
    for name, post in reversed(runner.post_steps):
        code, log = post()
        print(f"--- post: {name}\n{log}", end="", flush=True)
        report.append({"name": f"post: {name}", "outcome": "success" if code == 0 else "failure",
                       "seconds": 0.0, "log": log})
    return report


def read_secrets(path: Path | None) -> dict:
    if path is None:
        return {}
    pairs = (line.split("=", 1) for line in path.read_text().splitlines() if "=" in line and line[:1] != "#")
    return {k.strip(): v.strip() for k, v in pairs}


def fresh_dirs(runner: Runner) -> None:
    """A new machine: empty workspace, home and temp, owned by the runner user."""
    for path in (runner.workspace, runner.home, runner.temp):
        if path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        os.chown(path, runner.user.pw_uid, runner.user.pw_gid)
    for path in (runner.cache_dir, runner.tool_cache):
        path.mkdir(parents=True, exist_ok=True)
        os.chown(path, runner.user.pw_uid, runner.user.pw_gid)
    runner.summary.parent.mkdir(parents=True, exist_ok=True)
    runner.summary.touch()
    os.chown(runner.summary, runner.user.pw_uid, runner.user.pw_gid)


def default_branch(repo: str) -> str:
    result = subprocess.run(["git", "-c", "safe.directory=*", "-C", repo, "symbolic-ref", "--short", "HEAD"],
                            capture_output=True, text=True)
    return result.stdout.strip() or "main"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workflow", type=Path, default=Path(".github/workflows/retrain.yml"),
                        help="path inside the checked-out repository")
    parser.add_argument("--job", default=None, help="job id (default: the only job)")
    parser.add_argument("--repo", required=True, help="git repository to check out")
    parser.add_argument("--workspace", type=Path, required=True, help="the job's working directory")
    parser.add_argument("--user", required=True, help="non-root user that runs the steps")
    parser.add_argument("--secrets", type=Path, default=None, help="NAME=VALUE lines")
    parser.add_argument("--summary", type=Path, required=True, help="file GITHUB_STEP_SUMMARY points at")
    parser.add_argument("--tool-cache", type=Path, required=True)
    parser.add_argument("--cache-dir", type=Path, required=True, help="where actions/cache keeps its entries")
    parser.add_argument("--artifacts", type=Path, required=True)
    parser.add_argument("--tools", type=Path, default=None,
                        help="folder of programs the hosted image preinstalls (e.g. a gh stand-in), put on PATH")
    parser.add_argument("--until", default=None, help="stop after the step of this name (post steps still run)")
    parser.add_argument("--report", type=Path, default=None, help="JSON: every step's outcome, time and log")
    args = parser.parse_args(argv)

    if os.geteuid() != 0:
        parser.error("must start as root: it runs the steps as --user and only sudo steps as root")
    user = pwd.getpwnam(args.user)
    if user.pw_uid == 0:
        parser.error("--user must not be root")
    runner = Runner(args.repo, args.workspace.resolve(), user, read_secrets(args.secrets), args.summary.resolve(),
                    args.tool_cache.resolve(), args.cache_dir.resolve(), args.artifacts.resolve(),
                    default_branch=default_branch(args.repo), tools=args.tools.resolve() if args.tools else None)
    fresh_dirs(runner)
    show = subprocess.run(["git", "-c", "safe.directory=*", "-C", args.repo, "show", f"HEAD:{args.workflow}"],
                          capture_output=True, text=True, check=True)
    jobs = yaml.safe_load(show.stdout)["jobs"]
    job_id = args.job or next(iter(jobs))
    job = jobs[job_id]
    start = time.monotonic()
    deadline = start + 60 * float(job.get("timeout-minutes", 360))
    try:
        steps = run_job(runner, job, args.until, deadline)
    except Unsupported as err:
        print(f"run_workflow: cannot stand in for {err}", file=sys.stderr)
        return 2
    result = "failure" if runner.failed else "success"
    print(f"job {job_id}: {result} in {time.monotonic() - start:.1f} s", flush=True)
    if args.report:
        args.report.write_text(json.dumps({"job": job_id, "result": result,
                                           "seconds": round(time.monotonic() - start, 2), "steps": steps},
                                          indent=1))
    return 0 if result == "success" else 1


if __name__ == "__main__":
    sys.exit(main())
