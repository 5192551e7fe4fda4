#!/usr/bin/env python3
"""Offline validation of geoattn's deployment manifests (deploy/k8s, deploy/kserve).

* Kubernetes kinds: strict JSON-schema validation with kubernetes-validate's bundled schemas (unknown
  fields rejected), against the oldest and the newest Kubernetes version we claim (default 1.30 and 1.37).
* KServe kinds (InferenceService, ServingRuntime) and Kustomization: deploy/kserve/schema.json, a schema
  written from KServe's documented API, whose pod-level types reuse the Kubernetes schemas above.
* Cross-checks no schema can express: selectors match pod labels, probe and Service ports name real
  container ports, the HPA targets the Deployment, min <= max replicas, requests <= limits, the
  kustomization lists every manifest, an InferenceService's runtime exists and supports its format and
  protocol, an Indexed Job's worker count is its completions, and (with --binary) every GEOATTN_* variable is one
  the container's command reads (`geoattn serve --help`, `geoattn batch --help`).

    python3 deploy/validate.py                 # validate everything under deploy/
    python3 deploy/validate.py FILE...         # validate these files
    python3 deploy/validate.py --self-test     # prove that broken manifests are rejected
Exit status: 0 valid, 1 invalid (or a self-test case accepted), 2 usage / missing dependency.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import re
import subprocess
import sys
from pathlib import Path

try:
    import jsonschema
    import kubernetes_validate
    import yaml
    from referencing import Registry, Resource
except ImportError as e:  # pragma: no cover
    print(f"FATAL missing Python package: {e.name} (pip install -r bench/requirements.txt)", file=sys.stderr)
    sys.exit(2)

HERE = Path(__file__).resolve().parent
K8S_VERSIONS = ("1.30", "1.37")
K8S_SCHEMA_DIR = Path(kubernetes_validate.__file__).parent / "kubernetes-json-schema"


def load_docs(path: Path) -> list[dict]:
    with open(path) as f:
        docs = [d for d in yaml.safe_load_all(f) if d is not None]
    for d in docs:
        if not isinstance(d, dict):
            raise ValueError(f"{path}: a YAML document is not a mapping")
    return docs


def k8s_definitions(version: str) -> dict:
    d = K8S_SCHEMA_DIR / f"v{version}.0-local-strict" / "_definitions.json"
    return json.loads(d.read_text())


class Validator:
    def __init__(self, k8s_versions=K8S_VERSIONS, binary: Path | None = None):
        self.k8s_versions = k8s_versions
        self.binary = binary
        schema = json.loads((HERE / "kserve" / "schema.json").read_text())
        defs = Resource.from_contents(k8s_definitions(k8s_versions[-1]))
        root = Resource.from_contents(schema)
        registry = root @ (defs @ Registry())
        self.crd_validators = {}
        for key, ref in {
            ("serving.kserve.io/v1beta1", "InferenceService"): "inferenceService",
            ("serving.kserve.io/v1alpha1", "ServingRuntime"): "servingRuntime",
            ("serving.kserve.io/v1alpha1", "ClusterServingRuntime"): "servingRuntime",
            ("kustomize.config.k8s.io/v1beta1", "Kustomization"): "kustomization",
        }.items():
            sub = {"$schema": schema["$schema"], "$ref": f"{schema['$id']}#/$defs/{ref}"}
            self.crd_validators[key] = jsonschema.Draft202012Validator(sub, registry=registry)
        self._help: dict[str, set[str]] = {}

    # --- schema ---------------------------------------------------------------------------------------
    def schema_errors(self, doc: dict) -> list[str]:
        api, kind = doc.get("apiVersion"), doc.get("kind")
        if not isinstance(api, str) or not isinstance(kind, str):
            return ["apiVersion and kind must be strings"]
        key = (api, kind)
        if key in self.crd_validators:
            errs = sorted(self.crd_validators[key].iter_errors(doc), key=lambda e: list(e.path))
            return [f"{'.'.join(map(str, e.path)) or '<root>'}: {e.message}" for e in errs]
        if api.startswith("serving.kserve.io/") or api.startswith("kustomize."):
            return [f"no schema for {kind} {api} (add it to deploy/kserve/schema.json)"]
        out = []
        for v in self.k8s_versions:
            try:
                kubernetes_validate.validate(doc, v, strict=True)
            except kubernetes_validate.ValidationError as e:
                out.append(f"k8s {v}: {'.'.join(map(str, e.path)) or '<root>'}: {e.message}")
            except kubernetes_validate.SchemaNotFoundError as e:
                out.append(f"k8s {v}: {e.message}")
        return out

    # --- cross-checks ---------------------------------------------------------------------------------
    def semantic_errors(self, docs: list[tuple[Path, dict]]) -> list[str]:
        errs: list[str] = []
        by_kind: dict[str, list[tuple[Path, dict]]] = {}
        for path, d in docs:
            by_kind.setdefault(d.get("kind", ""), []).append((path, d))

        def name(d):
            return d.get("metadata", {}).get("name", "?")

        deployments = {name(d): d for _, d in by_kind.get("Deployment", [])}
        for _, d in by_kind.get("Deployment", []):
            spec = d.get("spec", {})
            sel = spec.get("selector", {}).get("matchLabels", {})
            labels = spec.get("template", {}).get("metadata", {}).get("labels", {})
            if not sel or any(labels.get(k) != v for k, v in sel.items()):
                errs.append(f"Deployment {name(d)}: selector {sel} does not match the pod labels {labels}")
            errs += self._pod_errors(f"Deployment {name(d)}", spec.get("template", {}).get("spec", {}))
        for _, s in by_kind.get("Service", []):
            sel = s.get("spec", {}).get("selector", {})
            targets = [
                dep for dep in deployments.values()
                if sel and all(dep["spec"]["template"]["metadata"].get("labels", {}).get(k) == v for k, v in sel.items())
            ]
            if not targets:
                errs.append(f"Service {name(s)}: selector {sel} matches no Deployment's pods")
            for port in s.get("spec", {}).get("ports", []):
                tp = port.get("targetPort", port.get("port"))
                if not valid_port(port.get("port")) or (isinstance(tp, int) and not valid_port(tp)):
                    errs.append(f"Service {name(s)}: port {port.get('port')!r} / targetPort {tp!r} is not in 1..65535")
                for dep in targets:
                    names, numbers = container_ports(dep["spec"]["template"]["spec"])
                    if (isinstance(tp, str) and tp not in names) or (isinstance(tp, int) and tp not in numbers):
                        errs.append(f"Service {name(s)}: targetPort {tp!r} is not a container port of Deployment {name(dep)}")
        for _, h in by_kind.get("HorizontalPodAutoscaler", []):
            spec = h.get("spec", {})
            ref = spec.get("scaleTargetRef", {})
            if ref.get("kind") == "Deployment" and ref.get("name") not in deployments:
                errs.append(f"HorizontalPodAutoscaler {name(h)}: targets Deployment {ref.get('name')!r}, which is not defined")
            if spec.get("minReplicas", 1) > spec.get("maxReplicas", 0):
                errs.append(f"HorizontalPodAutoscaler {name(h)}: minReplicas > maxReplicas")
            dep = deployments.get(ref.get("name"))
            if dep is not None:
                for m in spec.get("metrics", []):
                    res = m.get("resource", {})
                    if m.get("type") == "Resource" and res.get("target", {}).get("type") == "Utilization":
                        for c in dep["spec"]["template"]["spec"].get("containers", []):
                            if res.get("name") not in c.get("resources", {}).get("requests", {}):
                                errs.append(f"HorizontalPodAutoscaler {name(h)}: {res.get('name')} utilisation needs a {res.get('name')} request on container {c.get('name')}")
        for _, j in by_kind.get("Job", []):
            spec = j.get("spec", {})
            pod = spec.get("template", {}).get("spec", {})
            errs += self._pod_errors(f"Job {name(j)}", pod)
            if spec.get("backoffLimitPerIndex") is not None and pod.get("restartPolicy") != "Never":
                errs.append(f"Job {name(j)}: backoffLimitPerIndex needs restartPolicy Never")
            for c in pod.get("containers", []):
                if (c.get("args") or [None])[0] != "batch":
                    continue
                if spec.get("completionMode") != "Indexed":
                    errs.append(f"Job {name(j)}: `geoattn batch` shares its list by JOB_COMPLETION_INDEX, which only an Indexed Job sets")
                count = next((e.get("value") for e in c.get("env", []) if e.get("name") == "GEOATTN_BATCH_COUNT"), "1")
                if str(count) != str(spec.get("completions")):
                    errs.append(f"Job {name(j)}: GEOATTN_BATCH_COUNT {count} is not its completions {spec.get('completions')} (files would be skipped or done twice)")
        for _, p in by_kind.get("PodDisruptionBudget", []):
            sel = p.get("spec", {}).get("selector", {}).get("matchLabels", {})
            if not any(all(dep["spec"]["template"]["metadata"].get("labels", {}).get(k) == v for k, v in sel.items()) for dep in deployments.values()):
                errs.append(f"PodDisruptionBudget {name(p)}: selector {sel} matches no Deployment's pods")
        for path, k in by_kind.get("Kustomization", []):
            listed = {(path.parent / r).resolve() for r in k.get("resources", [])}
            for r in listed:
                if not r.exists():
                    errs.append(f"{path}: lists {r.name}, which does not exist")
            present = {p.resolve() for p in path.parent.glob("*.yaml") if p.name != path.name}
            for missing in sorted(present - listed):
                errs.append(f"{path}: does not list {missing.name}")

        runtimes = {name(d): d for kind in ("ServingRuntime", "ClusterServingRuntime") for _, d in by_kind.get(kind, [])}
        for _, r in runtimes.items():
            errs += self._pod_errors(f"ServingRuntime {name(r)}", r.get("spec", {}))
        for _, isvc in by_kind.get("InferenceService", []):
            pred = isvc.get("spec", {}).get("predictor", {})
            lo = pred.get("minReplicas", 1)
            hi = pred.get("maxReplicas", lo)
            if isinstance(lo, int) and isinstance(hi, int) and hi and lo > hi:
                errs.append(f"InferenceService {name(isvc)}: minReplicas > maxReplicas")
            if "containers" in pred:
                errs += self._pod_errors(f"InferenceService {name(isvc)}", pred)
            model = pred.get("model")
            if isinstance(model, dict) and model.get("runtime"):
                rt = runtimes.get(model["runtime"])
                if rt is None:
                    errs.append(f"InferenceService {name(isvc)}: runtime {model['runtime']!r} is not defined alongside it")
                else:
                    fmts = {f.get("name") for f in rt["spec"].get("supportedModelFormats", [])}
                    if model.get("modelFormat", {}).get("name") not in fmts:
                        errs.append(f"InferenceService {name(isvc)}: runtime {model['runtime']} does not support format {model.get('modelFormat', {}).get('name')!r}")
                    proto = model.get("protocolVersion")
                    if proto and proto not in rt["spec"].get("protocolVersions", ["v1"]):
                        errs.append(f"InferenceService {name(isvc)}: runtime {model['runtime']} does not speak protocol {proto}")
            if isinstance(model, dict):
                errs += resource_errors(f"InferenceService {name(isvc)} model", model.get("resources", {}))
        return errs

    def _pod_errors(self, where: str, pod: dict) -> list[str]:
        errs = []
        names, numbers = container_ports(pod)
        for c in pod.get("containers", []):
            cw = f"{where} container {c.get('name')}"
            # What the API server checks beyond the OpenAPI schema (image is optional there, ports unbounded).
            if not c.get("image"):
                errs.append(f"{cw}: no image")
            for p in c.get("ports", []):
                if not valid_port(p.get("containerPort")):
                    errs.append(f"{cw}: containerPort {p.get('containerPort')!r} is not in 1..65535")
            errs += resource_errors(cw, c.get("resources", {}))
            for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
                port = c.get(probe, {}).get("httpGet", {}).get("port")
                if port is None:
                    continue
                if (isinstance(port, str) and port not in names) or (isinstance(port, int) and port not in numbers):
                    errs.append(f"{cw}: {probe} port {port!r} is not one of its ports")
            for mount in c.get("volumeMounts", []):
                if mount.get("name") not in {v.get("name") for v in pod.get("volumes", [])}:
                    errs.append(f"{cw}: volumeMount {mount.get('name')!r} has no volume")
            for env in c.get("env", []):
                ref = env.get("valueFrom", {}).get("resourceFieldRef")
                if ref and ref.get("containerName", c.get("name")) != c.get("name"):
                    errs.append(f"{cw}: env {env.get('name')} reads the resources of another container")
                if ref and ref.get("resource", "").split(".")[-1] not in c.get("resources", {}).get(ref.get("resource", "").split(".")[0], {}):
                    errs.append(f"{cw}: env {env.get('name')} reads {ref.get('resource')}, which the container does not set")
                n = env.get("name", "")
                command = (c.get("args") or ["serve"])[0]
                if self.binary and n.startswith("GEOATTN_") and n not in self.command_env(command):
                    errs.append(f"{cw}: env {n} is not read by `geoattn {command}` (its --help lists: {', '.join(sorted(self.command_env(command)))})")
        return errs

    def command_env(self, command: str) -> set[str]:
        """The GEOATTN_* variables `geoattn <command> --help` names."""
        if command not in self._help:
            out = subprocess.run([str(self.binary), command, "--help"], capture_output=True, text=True, timeout=30)
            self._help[command] = set(re.findall(r"env: (GEOATTN_[A-Z0-9_]+)", out.stdout + out.stderr))
        return self._help[command]

    def validate(self, files: list[Path], quiet=False) -> int:
        docs: list[tuple[Path, dict]] = []
        bad = 0
        for f in files:
            try:
                for d in load_docs(f):
                    docs.append((f, d))
            except (yaml.YAMLError, ValueError) as e:
                print(f"ERROR {f}: not valid YAML: {e}")
                bad += 1
        for f, d in docs:
            errs = self.schema_errors(d)
            what = f"{d.get('kind')}/{d.get('metadata', {}).get('name', '?')}"
            if errs:
                bad += 1
                for e in errs:
                    print(f"ERROR {f} {what}: {e}")
            elif not quiet:
                print(f"ok    {f} {what}")
        try:
            semantic = self.semantic_errors(docs)
        except (KeyError, TypeError, AttributeError) as e:
            semantic = [f"cross-checks could not read the manifests (malformed structure): {e!r}"]
        for e in semantic:
            bad += 1
            print(f"ERROR {e}")
        return 1 if bad else 0


def valid_port(p) -> bool:
    return isinstance(p, int) and not isinstance(p, bool) and 1 <= p <= 65535


def container_ports(pod: dict) -> tuple[set, set]:
    names, numbers = set(), set()
    for c in pod.get("containers", []):
        for p in c.get("ports", []):
            names.add(p.get("name"))
            numbers.add(p.get("containerPort"))
    return names, numbers


_UNITS = {"": 1, "m": 1e-3, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12, "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40}


def quantity(q) -> float:
    m = re.fullmatch(r"([0-9.]+)([a-zA-Z]*)", str(q))
    if not m or m.group(2) not in _UNITS:
        raise ValueError(f"bad quantity {q!r}")
    return float(m.group(1)) * _UNITS[m.group(2)]


def resource_errors(where: str, res: dict) -> list[str]:
    errs = []
    req, lim = res.get("requests", {}), res.get("limits", {})
    for k in set(req) | set(lim):
        try:
            if k in req and k in lim and quantity(req[k]) > quantity(lim[k]):
                errs.append(f"{where}: {k} request {req[k]} exceeds its limit {lim[k]}")
        except ValueError as e:
            errs.append(f"{where}: {e}")
    return errs


def manifest_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.yaml") if p.is_file())


# --- negative tests -----------------------------------------------------------------------------------
def self_test(v: Validator) -> int:
    """Each case breaks one thing in a copy of the real manifests; every case must be rejected."""
    files = manifest_files(HERE)
    base = [(f, d) for f in files for d in load_docs(f)]

    def find(kind, pred=lambda d: True):
        for i, (_, d) in enumerate(base):
            if d.get("kind") == kind and pred(d):
                return i
        raise LookupError(kind)

    def container(d):
        return d["spec"]["template"]["spec"]["containers"][0]

    cases = {
        "Deployment replicas is a string": ("Deployment", lambda d: d["spec"].__setitem__("replicas", "two")),
        "Deployment container has an unknown field": ("Deployment", lambda d: container(d).__setitem__("imagePullPolicyy", "Always")),
        "Deployment container without image": ("Deployment", lambda d: container(d).pop("image")),
        "readiness probe on a port the container lacks": ("Deployment", lambda d: container(d)["readinessProbe"]["httpGet"].__setitem__("port", "htp")),
        "memory request above its limit": ("Deployment", lambda d: container(d)["resources"]["requests"].__setitem__("memory", "64Gi")),
        "Service selects no pods": ("Service", lambda d: d["spec"]["selector"].__setitem__("app.kubernetes.io/name", "other")),
        "Service port number out of range": ("Service", lambda d: d["spec"]["ports"][0].__setitem__("port", 70000)),
        "HPA without scaleTargetRef": ("HorizontalPodAutoscaler", lambda d: d["spec"].pop("scaleTargetRef")),
        "HPA minReplicas above maxReplicas": ("HorizontalPodAutoscaler", lambda d: d["spec"].__setitem__("minReplicas", 50)),
        "HPA on a Deployment that does not exist": ("HorizontalPodAutoscaler", lambda d: d["spec"]["scaleTargetRef"].__setitem__("name", "nope")),
        "InferenceService protocolVersion v3": ("InferenceService", lambda d: d["spec"]["predictor"]["model"].__setitem__("protocolVersion", "v3")),
        "InferenceService without predictor": ("InferenceService", lambda d: d["spec"].pop("predictor")),
        "InferenceService with both model and containers": ("InferenceService", lambda d: d["spec"]["predictor"].__setitem__("containers", [{"name": "x", "image": "y"}])),
        "InferenceService with an unknown runtime": ("InferenceService", lambda d: d["spec"]["predictor"]["model"].__setitem__("runtime", "tritonx")),
        "InferenceService with an invalid name": ("InferenceService", lambda d: d["metadata"].__setitem__("name", "Geo_Attn")),
        "InferenceService container port as a string": ("InferenceService", lambda d: d["spec"]["predictor"]["containers"][0]["ports"][0].__setitem__("containerPort", "8080"), lambda d: "containers" in d["spec"]["predictor"]),
        "ServingRuntime without containers": ("ServingRuntime", lambda d: d["spec"].pop("containers")),
        "ServingRuntime with an unknown protocol": ("ServingRuntime", lambda d: d["spec"]["protocolVersions"].append("v9")),
        "batch Job whose worker count is not its completions": ("Job", lambda d: d["spec"].__setitem__("completions", 5)),
        "batch Job that is not Indexed": ("Job", lambda d: d["spec"].pop("completionMode")),
        "batch Job retried per index with restarts in place": ("Job", lambda d: d["spec"]["template"]["spec"].__setitem__("restartPolicy", "OnFailure")),
        "batch Job reading the memory limit from a resource it does not set": ("Job", lambda d: container(d)["resources"].pop("requests")),
    }
    failures = 0
    for label, case in cases.items():
        kind, mutate = case[0], case[1]
        pred = case[2] if len(case) > 2 else (lambda d: "model" in d["spec"].get("predictor", {}) if d.get("kind") == "InferenceService" else True)
        docs = copy.deepcopy(base)
        i = find(kind, pred)
        mutate(docs[i][1])
        errs = v.schema_errors(docs[i][1])
        try:
            errs += v.semantic_errors(docs)
        except (KeyError, TypeError, AttributeError) as e:
            errs.append(f"cross-checks failed on malformed structure: {e!r}")
        if errs:
            print(f"ok    rejected: {label} ({errs[0][:110]})")
        else:
            print(f"FAIL  accepted: {label}")
            failures += 1
    # And the untouched manifests pass (so the cases above fail for their own reason).
    clean = v.semantic_errors(base) + [e for _, d in base for e in v.schema_errors(d)]
    if clean:
        print("FAIL  the unmodified manifests do not validate:", clean[:3])
        failures += 1
    print(f"self-test: {len(cases) - failures + (0 if clean else 1)} passed, {failures} failed")
    return 1 if failures else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", type=Path)
    ap.add_argument("--self-test", action="store_true", help="run the negative tests")
    ap.add_argument("--binary", type=Path, help="geoattn binary: check GEOATTN_* env names against its commands' --help")
    ap.add_argument("--k8s-versions", default=",".join(K8S_VERSIONS))
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args()
    if a.binary and not os.access(a.binary, os.X_OK):
        print(f"FATAL {a.binary} is not an executable", file=sys.stderr)
        return 2
    v = Validator(tuple(a.k8s_versions.split(",")), a.binary)
    if a.self_test:
        return self_test(v)
    files = a.files or manifest_files(HERE)
    return v.validate(files, a.quiet)


if __name__ == "__main__":
    sys.exit(main())
