#!/usr/bin/env python3
"""Offline checks of the deployment files under deploy/: CI runs it after the lints.

- Every document of every deploy/kubernetes/*.yaml is validated against the Kubernetes OpenAPI
  schemas bundled by the PyPI package kubernetes-validate, in strict mode (an unknown field is an
  error), for Kubernetes 1.30 (the oldest version the manifests are meant for) and for the newest
  version the installed package bundles. A kind it has no schema for is an error, not a warning.
- KEDA's ScaledObject is a custom resource, absent from those schemas. KEDA publishes its CRDs in
  its GitHub releases and Helm chart, neither of which is reachable offline; the package
  registries have only generated language bindings (npm @kubernetes-models/keda: compiled
  JavaScript validators that accept unknown fields; PyPI cloudcoil-models-keda: pydantic models
  that ignore them), no JSON schema. So ScaledObjects are checked against SCALED_OBJECT_SCHEMA
  below: a hand-written JSON schema of only the fields these manifests use, taken from KEDA's
  ScaledObject specification and its `external` scaler page. Any other field fails, even a real
  KEDA one: add it to the schema when a manifest starts using it.
- kustomization.yaml is checked against a hand-written schema too (the fields it uses); each of
  its resources must exist, and every manifest must be listed there or named in a comment there.
- The objects must agree with one another: one namespace; Service selectors, PodDisruptionBudget
  selectors and ScaledObject targets match workloads defined here; Service target ports, gRPC
  probe ports and the KEDA scaler address name ports that exist.
- deploy/slurm/sylva.sbatch must pass `bash -n`.
- The sylva flags used by the manifests, the sbatch script, compose.yaml and the systemd units are
  collected. With --sylva PATH each one must appear in `PATH SUBCOMMAND --help`; without it they
  are only listed.

YAML keys given twice are errors. Exits 1 naming the file, document, field and problem of every
error; 2 when kubernetes-validate is missing or lacks a requested Kubernetes version.

    python3 -m pip install kubernetes-validate
    python3 scripts/validate_manifests.py [--sylva target/debug/sylva] [--deploy DIR]
"""

import argparse
import pathlib
import re
import shlex
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
OLDEST_KUBERNETES = "1.30"
SUBCOMMANDS = ("coordinator", "worker", "submit", "status", "fetch", "render")


def fatal(message):
    print(f"validate_manifests: {message}", file=sys.stderr)
    sys.exit(2)


try:
    import jsonschema
    import yaml
    from kubernetes_validate import utils as kv
except ImportError as e:
    fatal(f"{e}; install it with: python3 -m pip install kubernetes-validate")

STRING = {"type": "string"}
STRING_MAP = {"type": "object", "additionalProperties": STRING}
INT32 = {"type": "integer", "minimum": 0, "maximum": 2**31 - 1}
DNS_NAME = {"type": "string", "pattern": r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?(\.[a-z0-9]([-a-z0-9]*[a-z0-9])?)*$",
            "maxLength": 253}
OBJECT_META = {
    "type": "object",
    "required": ["name"],
    "additionalProperties": False,
    "properties": {"name": DNS_NAME, "namespace": DNS_NAME, "labels": STRING_MAP,
                   "annotations": STRING_MAP},
}

# KEDA's ScaledObject (keda.sh/v1alpha1), the fields these manifests use: KEDA's "ScaledObject
# specification" (scaleTargetRef.name mandatory, apiVersion and kind defaulting to apps/v1
# Deployment; the replica counts and periods int32; triggers with a type and string metadata) and
# its "External" scaler page (metadata.scalerAddress, host:port). tasksPerWorker is what sylva's
# scaler reads: the target of outstanding tasks per replica.
SCALED_OBJECT_SCHEMA = {
    "type": "object",
    "required": ["apiVersion", "kind", "metadata", "spec"],
    "additionalProperties": False,
    "properties": {
        "apiVersion": {"const": "keda.sh/v1alpha1"},
        "kind": {"const": "ScaledObject"},
        "metadata": OBJECT_META,
        "spec": {
            "type": "object",
            "required": ["scaleTargetRef", "triggers"],
            "additionalProperties": False,
            "properties": {
                "scaleTargetRef": {
                    "type": "object",
                    "required": ["name"],
                    "additionalProperties": False,
                    "properties": {"apiVersion": STRING, "kind": STRING, "name": DNS_NAME},
                },
                "minReplicaCount": INT32,
                "maxReplicaCount": INT32,
                "pollingInterval": INT32,
                "cooldownPeriod": INT32,
                "triggers": {
                    "type": "array",
                    "minItems": 1,
                    "items": {
                        "type": "object",
                        "required": ["type", "metadata"],
                        "additionalProperties": False,
                        "properties": {"type": STRING, "metadata": STRING_MAP},
                        "if": {"properties": {"type": {"const": "external"}}},
                        "then": {
                            "properties": {
                                "metadata": {
                                    "required": ["scalerAddress", "tasksPerWorker"],
                                    "properties": {
                                        "scalerAddress": {"type": "string",
                                                          "pattern": r"^[A-Za-z0-9.-]+:[0-9]{1,5}$"},
                                        "tasksPerWorker": {"type": "string", "pattern": r"^[1-9][0-9]*$"},
                                    },
                                }
                            }
                        },
                    },
                },
            },
        },
    },
}

# kustomization.yaml (kustomize.config.k8s.io/v1beta1 Kustomization): the fields it uses.
KUSTOMIZATION_SCHEMA = {
    "type": "object",
    "required": ["apiVersion", "kind", "resources"],
    "additionalProperties": False,
    "properties": {
        "apiVersion": {"const": "kustomize.config.k8s.io/v1beta1"},
        "kind": {"const": "Kustomization"},
        "resources": {"type": "array", "minItems": 1, "items": STRING},
        "images": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["name"],
                "additionalProperties": False,
                "properties": {"name": STRING, "newName": STRING, "newTag": STRING, "digest": STRING},
            },
        },
    },
}

WORKLOAD_KINDS = ("Deployment", "StatefulSet", "DaemonSet")


class UniqueKeyLoader(yaml.SafeLoader):
    """A safe loader that refuses a key given twice in one mapping (PyYAML keeps the last)."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping", node.start_mark, f"found the key {key!r} twice",
                key_node.start_mark)
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def field_path(parts):
    """`spec.template.spec.containers[0].args` from a path of keys and indices."""
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(the document)"


class Report:
    """The errors found, each naming the file (relative to the repository when inside it)."""

    def __init__(self):
        self.errors = []

    @staticmethod
    def rel(path):
        path = pathlib.Path(path).resolve()
        return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)

    def error(self, path, where, field, message):
        line = f"{self.rel(path)}: {where}: {field}: {message}"
        if line not in self.errors:
            self.errors.append(line)


class Doc:
    """One YAML document of a manifest file."""

    def __init__(self, path, index, data):
        self.path, self.index, self.data = path, index, data

    @property
    def kind(self):
        return self.data.get("kind", "?")

    @property
    def name(self):
        meta = self.data.get("metadata")
        return meta.get("name", "?") if isinstance(meta, dict) else "?"

    @property
    def where(self):
        name = f" {self.name}" if self.name != "?" else ""
        return f"document {self.index} ({self.kind}{name})"


def load_documents(path, report):
    try:
        with path.open() as f:
            loaded = list(yaml.load_all(f, Loader=UniqueKeyLoader))
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark
        report.error(path, f"line {mark.line + 1}, column {mark.column + 1}", "YAML", e.problem)
        return None
    except (OSError, yaml.YAMLError) as e:
        report.error(path, "(file)", "YAML", " ".join(str(e).split()))
        return None
    docs = []
    for i, data in enumerate(loaded, 1):
        if data is None:
            continue
        if not isinstance(data, dict):
            report.error(path, f"document {i}", "(the document)", "is not a mapping")
            continue
        docs.append(Doc(path, i, data))
    return docs


def kubernetes_versions(requested):
    bundled = sorted({kv.major_minor(v) for v in kv.all_versions()},
                     key=lambda v: tuple(int(x) for x in v.split(".")))
    versions = requested or [OLDEST_KUBERNETES, bundled[-1]]
    missing = [v for v in versions if v not in bundled]
    if missing:
        fatal(f"kubernetes-validate bundles Kubernetes {', '.join(bundled)}, not {', '.join(missing)}")
    return list(dict.fromkeys(versions))


def validate_schema(doc, schema, report, what):
    validator = jsonschema.Draft202012Validator(schema)
    for e in sorted(validator.iter_errors(doc.data), key=lambda e: list(map(str, e.absolute_path))):
        report.error(doc.path, doc.where, field_path(e.absolute_path), f"{e.message} ({what})")


def validate_kubernetes(doc, versions, report):
    if doc.data.get("apiVersion") == "keda.sh/v1alpha1" and doc.kind == "ScaledObject":
        validate_schema(doc, SCALED_OBJECT_SCHEMA, report, "KEDA ScaledObject, hand-written schema")
        spec = doc.data.get("spec")
        spec = spec if isinstance(spec, dict) else {}
        lo, hi = spec.get("minReplicaCount", 0), spec.get("maxReplicaCount", 100)
        if isinstance(lo, int) and isinstance(hi, int) and lo > hi:
            report.error(doc.path, doc.where, "spec.minReplicaCount",
                         f"{lo} is above maxReplicaCount {hi}")
        return
    for version in versions:
        try:
            kv.validate(doc.data, version, strict=True)
        except kv.ValidationError as e:
            report.error(doc.path, doc.where, field_path(e.path), f"{e.message} (Kubernetes {version}, strict)")
            return
        except kv.SchemaNotFoundError as e:
            report.error(doc.path, doc.where, "apiVersion/kind", f"{e.message}: an unknown kind, "
                         "or a custom resource this script has no schema for")
            return
        except (KeyError, TypeError, AttributeError) as e:
            report.error(doc.path, doc.where, "apiVersion/kind", f"missing or malformed ({e})")
            return


def pod_template(doc):
    return (doc.data.get("spec") or {}).get("template") or {} if doc.kind in WORKLOAD_KINDS else None


def pod_labels(doc):
    return (pod_template(doc).get("metadata") or {}).get("labels") or {}


def containers(doc):
    tpl = pod_template(doc)
    return [] if tpl is None else [c for c in (tpl.get("spec") or {}).get("containers") or []]


def container_ports(cs):
    """The names and numbers of the ports of containers `cs`."""
    ports = [p for c in cs for p in c.get("ports") or []]
    return {p.get("name") for p in ports}, {p.get("containerPort") for p in ports}


def matches(selector, labels):
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def check_references(docs, report):
    """Checks that the objects agree with one another: namespace, selectors, names and ports.
    Runs only on documents that passed their schemas."""
    namespaces = {d.name for d in docs if d.kind == "Namespace"}
    workloads = [d for d in docs if d.kind in WORKLOAD_KINDS]
    services = {d.name: d for d in docs if d.kind == "Service"}

    def selects(selector):
        return [w for w in workloads if matches(selector, pod_labels(w))]

    for d in docs:
        ns = d.data["metadata"].get("namespace")
        if d.kind != "Namespace" and ns not in namespaces:
            report.error(d.path, d.where, "metadata.namespace",
                         f"{ns!r} is not the namespace defined here ({', '.join(sorted(namespaces))})")
        spec = d.data.get("spec") or {}
        if d.kind in WORKLOAD_KINDS:
            if not matches(spec["selector"].get("matchLabels"), pod_labels(d)):
                report.error(d.path, d.where, "spec.selector.matchLabels",
                             "does not match the pod template's labels")
            if d.kind == "StatefulSet" and spec.get("serviceName") not in services:
                report.error(d.path, d.where, "spec.serviceName",
                             f"no Service {spec.get('serviceName')!r} is defined")
            for ci, c in enumerate(containers(d)):
                _, numbers = container_ports([c])
                for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
                    port = ((c.get(probe) or {}).get("grpc") or {}).get("port")
                    if port is not None and port not in numbers:
                        report.error(d.path, d.where, f"spec.template.spec.containers[{ci}].{probe}.grpc.port",
                                     f"{port} is not one of the container's ports")
        if d.kind == "Service":
            targets = selects(spec.get("selector"))
            if not targets:
                report.error(d.path, d.where, "spec.selector", "selects no workload defined here")
                continue
            named, numbers = container_ports([c for w in targets for c in containers(w)])
            for pi, p in enumerate(spec.get("ports") or []):
                t = p.get("targetPort", p.get("port"))
                if t not in (named if isinstance(t, str) else numbers):
                    report.error(d.path, d.where, f"spec.ports[{pi}].targetPort",
                                 f"{t!r} is not a container port of {', '.join(w.name for w in targets)}")
        if d.kind == "PodDisruptionBudget" and not selects(spec["selector"].get("matchLabels")):
            report.error(d.path, d.where, "spec.selector.matchLabels", "selects no workload defined here")
        if d.kind == "ScaledObject":
            ref = spec["scaleTargetRef"]
            kind = ref.get("kind", "Deployment")
            if not any(w.kind == kind and w.name == ref["name"] for w in workloads):
                report.error(d.path, d.where, "spec.scaleTargetRef", f"no {kind} {ref['name']!r} is defined")
            for ti, t in enumerate(spec["triggers"]):
                if t["type"] != "external":
                    continue
                address = t["metadata"]["scalerAddress"]
                m = re.match(r"^([a-z0-9-]+)\.([a-z0-9-]+)\.svc(?:\.cluster\.local)?:(\d+)$", address)
                svc = services.get(m.group(1)) if m else None
                if not (svc and m.group(2) == svc.data["metadata"].get("namespace")
                        and any(p.get("port") == int(m.group(3)) for p in svc.data["spec"].get("ports") or [])):
                    report.error(d.path, d.where, f"spec.triggers[{ti}].metadata.scalerAddress",
                                 f"{address!r} is not SERVICE.NAMESPACE.svc.cluster.local:PORT of a Service here")


def check_kustomization(kdir, manifest_files, report):
    path = kdir / "kustomization.yaml"
    if not path.exists():
        report.error(path, "(file)", "(file)", "missing")
        return
    docs = load_documents(path, report)
    if docs is None:
        return
    if len(docs) != 1:
        report.error(path, "(file)", "(file)", f"holds {len(docs)} documents, not one")
        return
    validate_schema(docs[0], KUSTOMIZATION_SCHEMA, report, "Kustomization, hand-written schema")
    listed = docs[0].data.get("resources") or []
    for i, r in enumerate(listed):
        if not isinstance(r, str) or not (kdir / r).is_file():
            report.error(path, docs[0].where, f"resources[{i}]", f"{r!r} is not a file in {report.rel(kdir)}")
    comments = "\n".join(line for line in path.read_text().splitlines() if line.lstrip().startswith("#"))
    for f in manifest_files:
        if f.name not in listed and f.name not in comments:
            report.error(path, docs[0].where, "resources",
                         f"{f.name} is neither listed nor named in a comment (an optional part)")


# --- sylva flags -------------------------------------------------------------------------------

def flags_of(tokens):
    return [t.split("=", 1)[0] for t in tokens if t.startswith("-") and t not in ("-", "--")]


def invocations_in_shell(path, report):
    """(subcommand, flags) of each command of a script that runs `"${sylva[@]}" SUB ...` (anywhere
    in the line, e.g. after srun) or `sylva SUB ...` (at the start of a line), with the flags of
    the arrays it expands (`"${name[@]}"`) taken from their assignments in the script."""
    text = re.sub(r"\\\n", " ", path.read_text())
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#")]
    arrays = {}
    for line in lines:
        for name, body in re.findall(r"\b(\w+)\+?=\(([^)]*)\)", line):
            try:
                arrays.setdefault(name, []).extend(flags_of(shlex.split(body)))
            except ValueError:
                pass
    found = []
    for line in lines:
        m = re.search(r"(?:\"\$\{sylva\[@\]\}\"|^\s*(?:exec\s+)?sylva)\s+(" + "|".join(SUBCOMMANDS) + r")\b(.*)", line)
        if not m:
            continue
        try:
            tokens = shlex.split(m.group(2))
        except ValueError as e:
            report.error(path, "shell", m.group(1), f"cannot split the command line: {e}")
            continue
        flags = []
        for t in tokens:
            if t in ("&", "&&", "||", "|", ";") or re.match(r"^\d*[<>]", t):
                break
            for name in re.findall(r"\$\{(\w+)\[@\]\}", t):
                flags.extend(arrays.get(name, []))
            if t.startswith("-"):
                flags.extend(flags_of([t]))
        found.append((m.group(1), flags))
    return found


def collect_invocations(deploy, k8s_docs, report):
    """[(file, where, subcommand, flags)] of every sylva command line in the deployment files."""
    out = []
    for d in k8s_docs:
        for ci, c in enumerate(containers(d)):
            args = [str(a) for a in c.get("args") or []]
            if args and args[0] in SUBCOMMANDS and "sylva" in str(c.get("image", "")):
                out.append((d.path, f"{d.where} containers[{ci}]", args[0], flags_of(args[1:])))
    compose = deploy / "compose.yaml"
    if compose.exists():
        for doc in load_documents(compose, report) or []:
            for name, svc in (doc.data.get("services") or {}).items():
                cmd = svc.get("command") if isinstance(svc, dict) else None
                if isinstance(cmd, str):
                    cmd = shlex.split(cmd)
                if cmd and cmd[0] in SUBCOMMANDS:
                    out.append((compose, f"service {name}", cmd[0], flags_of([str(a) for a in cmd[1:]])))
    for unit in sorted((deploy / "systemd").glob("*.service")):
        for line in unit.read_text().splitlines():
            if line.startswith("ExecStart="):
                tokens = shlex.split(line.split("=", 1)[1])
                if len(tokens) > 1 and tokens[0].endswith("sylva") and tokens[1] in SUBCOMMANDS:
                    out.append((unit, "ExecStart", tokens[1], flags_of(tokens[2:])))
    sbatch = deploy / "slurm" / "sylva.sbatch"
    if sbatch.exists():
        found = invocations_in_shell(sbatch, report)
        subs = {s for s, _ in found}
        for needed in ("coordinator", "worker", "submit"):
            if needed not in subs:
                report.error(sbatch, "shell", needed, f"found no `sylva {needed}` command line to check")
        out.extend((sbatch, "shell", s, f) for s, f in found)
    return out


def help_flags(sylva, sub):
    result = subprocess.run([sylva, sub, "--help"], capture_output=True, text=True, timeout=60)
    if result.returncode != 0:
        fatal(f"`{sylva} {sub} --help` failed ({result.returncode}): {result.stderr.strip()}")
    return set(re.findall(r"(?<![\w-])(--[a-z0-9][a-z0-9-]*|-[A-Za-z])(?![\w-])", result.stdout))


def check_flags(invocations, sylva, report):
    used = {}
    for _, _, sub, flags in invocations:
        used.setdefault(sub, set()).update(flags)
    if sylva is None:
        listed = "; ".join(f"{s}: {' '.join(sorted(f))}" for s, f in sorted(used.items()))
        print(f"sylva flags not checked (no --sylva PATH); used: {listed}")
        return
    known = {sub: help_flags(sylva, sub) for sub in used}
    for path, where, sub, flags in invocations:
        for flag in flags:
            if flag not in known[sub]:
                report.error(path, where, f"sylva {sub} {flag}", f"not in `{sylva} {sub} --help`")
    print(f"sylva flags checked against {sylva}: {sum(len(f) for f in used.values())} "
          f"(in {', '.join(sorted(used))})")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--deploy", type=pathlib.Path, default=ROOT / "deploy",
                        help="the deploy folder to check (default: this repository's)")
    parser.add_argument("--sylva", help="a sylva binary whose --help the flags are checked against")
    parser.add_argument("--kubernetes-version", action="append", dest="versions",
                        help=f"validate against this Kubernetes version (repeatable; default "
                             f"{OLDEST_KUBERNETES} and the newest bundled)")
    args = parser.parse_args()
    deploy = args.deploy.resolve()
    report = Report()
    versions = kubernetes_versions(args.versions)

    kdir = deploy / "kubernetes"
    files = sorted(p for p in kdir.glob("*.yaml") if p.name != "kustomization.yaml")
    if not files:
        report.error(kdir, "(folder)", "(folder)", "holds no manifests")
    docs = []
    for f in files:
        file_docs = load_documents(f, report)
        if file_docs is None:
            continue
        if not file_docs:
            report.error(f, "(file)", "(file)", "holds no document")
        for d in file_docs:
            validate_kubernetes(d, versions, report)
        docs.extend(file_docs)
    check_kustomization(kdir, files, report)
    if report.errors:
        print("cross-references not checked: they need every document valid first", file=sys.stderr)
    else:
        check_references(docs, report)

    sbatch = deploy / "slurm" / "sylva.sbatch"
    if sbatch.exists():
        r = subprocess.run(["bash", "-n", str(sbatch)], capture_output=True, text=True)
        if r.returncode != 0:
            report.error(sbatch, "shell", "(syntax)", r.stderr.strip().replace("\n", " "))
    else:
        report.error(sbatch, "(file)", "(file)", "missing")
    check_flags(collect_invocations(deploy, docs, report), args.sylva, report)

    for e in report.errors:
        print(f"error: {e}", file=sys.stderr)
    if report.errors:
        print(f"deploy manifests: {len(report.errors)} errors", file=sys.stderr)
        return 1
    print(f"deploy manifests: {len(docs)} documents in {len(files)} files valid (Kubernetes "
          f"{' and '.join(versions)}, strict; ScaledObject and Kustomization by hand-written schemas)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
