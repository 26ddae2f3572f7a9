"""The shipped deploy files: every YAML under deploy/ is checked here, offline, in about a second (Ray's import).

- cluster.yaml, cluster-local.yaml: Ray's own cluster-config checks, as `ray up` runs them (prepare_config fills in
  the provider's defaults, validate_config checks the result against ray/autoscaler/ray-schema.json, whose objects
  are closed: an unknown or misspelled key fails).
- rayjob.yaml: no KubeRay CRD is installed here, so the keys it may use are listed per level below, from KubeRay's
  ray.io/v1 types (ray-operator/apis/ray/v1/rayjob_types.go and raycluster_types.go: the json tags of RayJobSpec,
  RayClusterSpec, HeadGroupSpec, WorkerGroupSpec) and, for pods, a subset of Kubernetes' core/v1 fields. A key
  outside them fails, as does a manifest without what evoctl needs: `evoctl train ... --run-dir` on a mounted claim,
  retries, the shared compilation cache on every node.
- volumes.yaml: the claims rayjob.yaml mounts.
"""

from __future__ import annotations

import copy
import shlex
from pathlib import Path

import pytest
import yaml

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
CLUSTER_CONFIGS = ["cluster.yaml", "cluster-local.yaml"]
CHECKED = set(CLUSTER_CONFIGS) | {"rayjob.yaml", "volumes.yaml"}


def load(name: str):
    return yaml.safe_load((DEPLOY / name).read_text())


def test_every_shipped_yaml_is_checked():
    assert {p.name for p in DEPLOY.glob("*.y*ml")} == CHECKED


# --- Ray cluster launcher configs -----------------------------------------------------------------------------

@pytest.mark.parametrize("name", CLUSTER_CONFIGS)
def test_cluster_config_passes_rays_validator(name):
    """What `ray up` checks (commands._bootstrap_config): the provider's defaults merged in, which keeps every key
    of the file (the local provider also moves its global min_workers into its one node type), then the schema."""
    from ray.autoscaler._private.util import prepare_config, validate_config

    validate_config(prepare_config(load(name)))


def test_rays_validator_rejects_an_unknown_key():
    """The check above has teeth: the schema closes its objects, so a misspelled key fails."""
    import jsonschema
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = load("cluster.yaml")
    config["docker"]["run_option"] = config["docker"].pop("run_options")
    with pytest.raises(jsonschema.ValidationError):
        validate_config(prepare_config(config))


def test_cluster_yaml_shares_the_compilation_cache():
    """Every container of the AWS cluster runs with JAX_COMPILATION_CACHE_DIR on a filesystem every host mounts at
    the same path (before its container starts), and the dashboard stays off the open interfaces."""
    config = load("cluster.yaml")
    options = " ".join(config["docker"]["run_options"]).split()
    env = dict(options[i + 1].split("=", 1) for i, o in enumerate(options) if o in ("-e", "--env"))
    volumes = [options[i + 1].split(":") for i, o in enumerate(options) if o in ("-v", "--volume")]
    assert "head_run_options" not in config["docker"] and "worker_run_options" not in config["docker"]
    cache = env["JAX_COMPILATION_CACHE_DIR"]
    mounted = [dst for src, dst, *_ in volumes if cache.startswith(dst.rstrip("/") + "/")]
    assert mounted, f"{cache} is not under a directory mounted into the containers"
    src = next(s for s, d, *_ in volumes if d == mounted[0])
    init = " ".join(config["initialization_commands"])
    assert "mount -t nfs4" in init and src in init, "the hosts do not mount the shared cache filesystem"
    for node_type in config["available_node_types"].values():
        assert "initialization_commands" not in node_type  # would replace the global list on that node type
        assert "docker" not in node_type
    head = " ".join(config["head_start_ray_commands"])
    assert "--dashboard-host=0.0.0.0" not in head.replace(" --dashboard-host ", " --dashboard-host=")


# --- KubeRay RayJob -------------------------------------------------------------------------------------------

OBJECT = {"apiVersion", "kind", "metadata", "spec"}
OBJECT_META = {"name", "namespace", "labels", "annotations"}
RAYJOB_SPEC = {  # RayJobSpec
    "activeDeadlineSeconds", "backoffLimit", "rayClusterSpec", "submitterPodTemplate", "metadata", "clusterSelector",
    "submitterConfig", "managedBy", "deletionStrategy", "entrypoint", "runtimeEnvYAML", "jobId", "submissionMode",
    "entrypointResources", "entrypointNumCpus", "entrypointNumGpus", "ttlSecondsAfterFinished",
    "shutdownAfterJobFinishes", "suspend"}
SUBMISSION_MODES = {"K8sJobMode", "HTTPMode", "InteractiveMode", "SidecarMode"}
RAYCLUSTER_SPEC = {
    "upgradeStrategy", "authOptions", "suspend", "managedBy", "autoscalerOptions", "headServiceAnnotations",
    "enableInTreeAutoscaling", "gcsFaultToleranceOptions", "headGroupSpec", "rayVersion", "workerGroupSpecs"}
HEAD_GROUP = {"template", "headService", "enableIngress", "resources", "labels", "rayStartParams", "serviceType"}
WORKER_GROUP = {"suspend", "groupName", "replicas", "minReplicas", "maxReplicas", "idleTimeoutSeconds", "resources",
                "labels", "rayStartParams", "template", "scaleStrategy", "numOfHosts"}
# Kubernetes core/v1, the fields a Ray pod template is likely to need.
POD_TEMPLATE = {"metadata", "spec"}
POD_SPEC = {"containers", "initContainers", "volumes", "restartPolicy", "terminationGracePeriodSeconds",
            "nodeSelector", "affinity", "tolerations", "serviceAccountName", "securityContext", "imagePullSecrets",
            "priorityClassName", "schedulerName"}
CONTAINER = {"name", "image", "imagePullPolicy", "command", "args", "env", "envFrom", "resources", "volumeMounts",
             "ports", "lifecycle", "securityContext", "workingDir", "readinessProbe", "livenessProbe",
             "startupProbe"}
ENV_VAR = {"name", "value", "valueFrom"}
VOLUME_MOUNT = {"name", "mountPath", "readOnly", "subPath"}
VOLUME = {"name", "persistentVolumeClaim", "emptyDir", "configMap", "secret", "hostPath", "nfs"}
PVC_SOURCE = {"claimName", "readOnly"}
RESOURCES = {"requests", "limits"}
PVC_SPEC = {"accessModes", "resources", "storageClassName", "volumeMode", "volumeName", "selector", "dataSource"}


def keys(obj, allowed, where):
    assert isinstance(obj, dict), f"{where}: not a mapping"
    unknown = set(obj) - allowed
    assert not unknown, f"{where}: keys {sorted(unknown)} are not fields of this object"
    return obj


def check_pod_template(template, where):
    keys(template, POD_TEMPLATE, where)
    if "metadata" in template:
        keys(template["metadata"], OBJECT_META, f"{where}.metadata")
    spec = keys(template["spec"], POD_SPEC, f"{where}.spec")
    for i, c in enumerate(spec["containers"]):
        keys(c, CONTAINER, f"{where}.spec.containers[{i}]")
        for e in c.get("env", []):
            keys(e, ENV_VAR, f"{where}.spec.containers[{i}].env")
            assert ("value" in e) != ("valueFrom" in e) and isinstance(e.get("value", ""), str)
        for m in c.get("volumeMounts", []):
            keys(m, VOLUME_MOUNT, f"{where}.spec.containers[{i}].volumeMounts")
        if "resources" in c:
            keys(c["resources"], RESOURCES, f"{where}.spec.containers[{i}].resources")
    for v in spec.get("volumes", []):
        keys(v, VOLUME, f"{where}.spec.volumes")
        assert len(v) == 2, f"{where}.spec.volumes: {v['name']} needs exactly one source"
        if "persistentVolumeClaim" in v:
            keys(v["persistentVolumeClaim"], PVC_SOURCE, f"{where}.spec.volumes.persistentVolumeClaim")


def claims(template):
    """{mountPath: claim name} of the first container's mounts of persistent volume claims."""
    spec = template["spec"]
    by_name = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in spec.get("volumes", [])
               if "persistentVolumeClaim" in v}
    return {m["mountPath"]: by_name[m["name"]] for m in spec["containers"][0].get("volumeMounts", [])
            if m["name"] in by_name}


def env(template):
    return {e["name"]: e.get("value") for e in template["spec"]["containers"][0].get("env", [])}


def under(path, mounts):
    return [m for m in mounts if path == m or path.startswith(m.rstrip("/") + "/")]


@pytest.fixture
def rayjob():
    return load("rayjob.yaml")


def test_rayjob_uses_only_kuberay_fields(rayjob):
    keys(rayjob, OBJECT, "RayJob")
    assert rayjob["apiVersion"] == "ray.io/v1" and rayjob["kind"] == "RayJob"
    keys(rayjob["metadata"], OBJECT_META, "metadata")
    spec = keys(rayjob["spec"], RAYJOB_SPEC, "spec")
    assert spec.get("submissionMode", "K8sJobMode") in SUBMISSION_MODES
    cluster = keys(spec["rayClusterSpec"], RAYCLUSTER_SPEC, "spec.rayClusterSpec")
    head = keys(cluster["headGroupSpec"], HEAD_GROUP, "headGroupSpec")
    check_pod_template(head["template"], "headGroupSpec.template")
    groups = cluster["workerGroupSpecs"]
    for i, group in enumerate(groups):
        keys(group, WORKER_GROUP, f"workerGroupSpecs[{i}]")
        check_pod_template(group["template"], f"workerGroupSpecs[{i}].template")
        assert 0 <= group["minReplicas"] <= group.get("replicas", 0) <= group["maxReplicas"]
    assert len({g["groupName"] for g in groups}) == len(groups)
    for group in [head] + groups:  # map[string]string in the CRD: a bare YAML number is refused
        assert all(isinstance(v, str) for v in group.get("rayStartParams", {}).values())


def test_rayjob_trains_a_run_dir_on_a_claim_and_retries(rayjob):
    spec = rayjob["spec"]
    argv = shlex.split(spec["entrypoint"])
    assert argv[:2] == ["evoctl", "train"] and "--run-dir" in argv
    run_dir = argv[argv.index("--run-dir") + 1]
    head = spec["rayClusterSpec"]["headGroupSpec"]["template"]
    assert under(run_dir, claims(head)), f"--run-dir {run_dir} is not on a persistent volume claim of the head"
    # A retry reruns the same entrypoint on a new RayCluster; `evoctl train --run-dir X` then continues X.
    assert spec["backoffLimit"] > 0


def test_rayjob_shares_the_compilation_cache(rayjob):
    """Every Ray pod (head and each worker group) runs with the same JAX_COMPILATION_CACHE_DIR, on the same
    ReadWriteMany claim mounted at the same path."""
    cluster = rayjob["spec"]["rayClusterSpec"]
    templates = [cluster["headGroupSpec"]["template"]] + [g["template"] for g in cluster["workerGroupSpecs"]]
    caches = {env(t).get("JAX_COMPILATION_CACHE_DIR") for t in templates}
    assert len(caches) == 1 and None not in caches, caches
    cache = caches.pop()
    volumes = {p["metadata"]["name"]: p for p in yaml.safe_load_all((DEPLOY / "volumes.yaml").read_text())}
    used = set()
    for t in templates:
        mounts = claims(t)
        found = under(cache, mounts)
        assert found, f"{cache} is not on a claim mounted in every Ray pod"
        used.add((found[0], mounts[found[0]]))
    assert len(used) == 1, used
    (_, claim), = used
    assert volumes[claim]["spec"]["accessModes"] == ["ReadWriteMany"]


def test_rayjob_dashboard_binding(rayjob):
    """The dashboard (the job server) listens on all interfaces only where a submitter outside the head pod must
    reach it through the head's service: K8sJobMode (KubeRay's default) and HTTPMode."""
    spec = rayjob["spec"]
    host = spec["rayClusterSpec"]["headGroupSpec"].get("rayStartParams", {}).get("dashboard-host")
    if host == "0.0.0.0":
        assert spec.get("submissionMode", "K8sJobMode") in ("K8sJobMode", "HTTPMode")
    assert not spec["rayClusterSpec"]["headGroupSpec"].get("enableIngress", False)
    assert spec["rayClusterSpec"]["headGroupSpec"].get("serviceType", "ClusterIP") == "ClusterIP"


def test_rayjob_claims_are_shipped(rayjob):
    docs = list(yaml.safe_load_all((DEPLOY / "volumes.yaml").read_text()))
    for d in docs:
        keys(d, OBJECT, "PersistentVolumeClaim")
        assert d["apiVersion"] == "v1" and d["kind"] == "PersistentVolumeClaim"
        keys(d["metadata"], OBJECT_META, "metadata")
        keys(d["spec"], PVC_SPEC, "spec")
        keys(d["spec"]["resources"], RESOURCES, "spec.resources")
        assert d["spec"]["resources"]["requests"]["storage"]
    cluster = rayjob["spec"]["rayClusterSpec"]
    templates = [cluster["headGroupSpec"]["template"]] + [g["template"] for g in cluster["workerGroupSpecs"]]
    named = {c for t in templates for c in claims(t).values()}
    assert named == {d["metadata"]["name"] for d in docs}


def test_rayjob_check_has_teeth(rayjob):
    """A field KubeRay does not have, or a RayJob without retries, fails."""
    bad = copy.deepcopy(rayjob)
    bad["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]["replica"] = 2
    with pytest.raises(AssertionError, match="replica"):
        test_rayjob_uses_only_kuberay_fields(bad)
    bad = copy.deepcopy(rayjob)
    bad["spec"]["backoffLimit"] = 0
    with pytest.raises(AssertionError):
        test_rayjob_trains_a_run_dir_on_a_claim_and_retries(bad)
