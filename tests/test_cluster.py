"""The cluster configs (cluster/): every file loads, every command names a job, options and a
config that exist, and what each job asks Ray for fits the cluster the files describe."""

import re
import shlex
from functools import lru_cache

import pytest
import yaml

from conftest import REPO, run_job
from empire.cluster import job_demands, misfits
from empire.config import load_config

CLUSTER = REPO / "cluster"
JOB_NAMES = {"build_dataset", "annotate", "stage1", "plan_cache", "stage2", "evaluate"}


def _documents():
    return {path.relative_to(CLUSTER).as_posix(): list(yaml.safe_load_all(path.read_text()))
            for path in sorted(CLUSTER.rglob("*.yaml"))}


def launcher_nodes() -> list[dict]:
    config = yaml.safe_load((CLUSTER / "a40.yaml").read_text())
    types = config["available_node_types"]
    nodes = [types[config["head_node_type"]]["resources"]]
    for name, node in types.items():
        if name != config["head_node_type"]:
            nodes += [node["resources"]] * node["max_workers"]
    return nodes


def kuberay_nodes(spec: dict) -> list[dict]:
    def resources(group: dict) -> dict:
        params = group["rayStartParams"]
        limits = group["template"]["spec"]["containers"][0]["resources"]["limits"]
        cpus, gpus = float(params["num-cpus"]), float(params.get("num-gpus", 0))
        assert float(limits["cpu"]) == cpus and float(limits.get("nvidia.com/gpu", 0)) == gpus, group
        return {"CPU": cpus, "GPU": gpus}

    nodes = [resources(spec["headGroupSpec"])]
    for group in spec["workerGroupSpecs"]:
        nodes += [resources(group)] * group["maxReplicas"]
    return nodes


@lru_cache(maxsize=None)
def job_options(job: str) -> set[str]:
    """The options a job's command line knows, from its --help (its parser, in this process)."""
    done = run_job(f"{job}.py", "--help")
    assert done.returncode == 0, done.stderr[-3000:]
    return set(re.findall(r"--[a-z][a-z-]*", done.stdout))


def check_command(command: str, nodes: list[dict]) -> str:
    """A job command: the script exists, every option is the job's, the config and overrides
    load, and the job's resources fit `nodes`; returns the job's name."""
    tokens = shlex.split(command)
    script = next(t for t in tokens if t.startswith("jobs/") and t.endswith(".py"))
    job = script[len("jobs/"):-len(".py")]
    assert (REPO / script).exists() and job in JOB_NAMES, command
    args = tokens[tokens.index(script) + 1:]
    unknown = [a for a in args if a.startswith("--") and a not in job_options(job)]
    assert not unknown, (job, unknown)
    config = args[args.index("--config") + 1]
    overrides = [a for a in args if "=" in a and not a.startswith("-")]
    cfg = load_config(config, overrides)
    assert misfits(job_demands(job, cfg), nodes) == [], (job, misfits(job_demands(job, cfg), nodes))
    return job


def test_every_file_loads_and_names_its_kind():
    documents = _documents()
    kinds = {name: [d.get("kind", "launcher") for d in docs] for name, docs in documents.items()}
    assert kinds["a40.yaml"] == ["launcher"] and kinds["kuberay/raycluster.yaml"] == ["RayCluster"]
    assert kinds["kuberay/rayservice.yaml"] == ["RayService"]
    assert {n for n, k in kinds.items() if k == ["RayJob"]} == {
        f"kuberay/rayjob-{s}.yaml" for s in ("build", "annotate", "stage1", "plan-cache", "stage2", "evaluate")}


def test_the_walkthrough_commands_run_the_pipeline_on_the_launcher_cluster():
    text = (CLUSTER / "README.md").read_text()
    commands = [c for c in re.findall(r"```bash\n(.*?)```", text, re.S) if "jobs/" in c]
    nodes = launcher_nodes()
    assert nodes[0]["GPU"] == 0 and all(n["GPU"] == 8 for n in nodes[1:])
    jobs = [check_command(c.strip(), nodes) for c in commands]
    assert jobs == ["build_dataset", "annotate", "stage1", "plan_cache", "stage2", "evaluate"]
    # The paper's training: 8 A40s, one worker each, on one node.
    for stage in ("stage1", "stage2"):
        resources = getattr(load_config("paper"), stage).resources
        assert resources.workers * resources.gpus == 8


def test_each_rayjob_fits_the_raycluster_and_matches_the_walkthrough():
    documents = _documents()
    cluster = documents["kuberay/raycluster.yaml"][0]
    nodes = kuberay_nodes(cluster["spec"])
    readme = [shlex.split(c) for c in re.findall(r"```bash\n(.*?)```", (CLUSTER / "README.md").read_text(), re.S)
              if "jobs/" in c]
    walkthrough = {tuple(t[t.index("--") + 2:]) for t in readme}  # after `-- <the venv's python>`
    for name, (job,) in documents.items():
        if not name.startswith("kuberay/rayjob-"):
            continue
        assert job["spec"]["clusterSelector"]["ray.io/cluster"] == cluster["metadata"]["name"]
        entrypoint = job["spec"]["entrypoint"]
        check_command(entrypoint, nodes)
        assert tuple(shlex.split(entrypoint)[1:]) in walkthrough, name  # the same command as the README's


def test_the_rayservice_serves_the_paper_config_on_its_gpus():
    (service,) = _documents()["kuberay/rayservice.yaml"]
    served = yaml.safe_load(service["spec"]["serveConfigV2"])["applications"]
    assert served == yaml.safe_load((REPO / "serve" / "config.paper.yaml").read_text())["applications"]
    args = served[0]["args"]
    gpus = sum(n["GPU"] for n in kuberay_nodes(service["spec"]["rayClusterConfig"]))
    asked = sum(args[d]["replicas"] * args[d].get("gpus", 0) for d in ("planner_deployment", "actor_deployment"))
    assert 0 < asked <= gpus
    assert served[0]["import_path"] == "serve.app:build_app" and (REPO / "serve" / "app.py").exists()


def test_a_job_that_does_not_fit_is_named():
    nodes = launcher_nodes()
    cfg = load_config("paper", ["stage1.resources.workers=32"])
    problems = misfits(job_demands("stage1", cfg), nodes)
    assert problems and "stage1.resources" in problems[0] and "stage1.resources.workers=16" in problems[0]
    with pytest.raises(ValueError, match="no resource demands known"):
        job_demands("audit", cfg)


@pytest.mark.parametrize("job", ["build_dataset", "stage1", "stage2", "plan_cache", "evaluate"])
def test_every_shortfall_at_once_and_overrides_that_fit(job):
    """The paper preset on this 2-CPU machine: every shortfall named at once (not one per rerun),
    and the overrides they suggest, applied together, fit."""
    from empire.cluster import fitting_command, shortfalls

    node = [{"CPU": 2.0}]
    cfg = load_config("paper")
    problems, overrides = shortfalls(job_demands(job, cfg), node)
    assert problems and overrides
    fixed = load_config("paper", [f"{k}={v}" for k, v in overrides.items()])
    assert shortfalls(job_demands(job, fixed), node) == ([], {}), (job, overrides)
    command = fitting_command(overrides, [f"jobs/{job}.py", "--config", "paper", "data.fit_workers=2"])
    assert command.startswith(f"python jobs/{job}.py --config paper")
    assert command.endswith(" ".join(f"{k}={v}" for k, v in overrides.items()))
    if "data.fit_workers" in overrides:
        assert "data.fit_workers=2" not in command
