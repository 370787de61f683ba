#!/usr/bin/env python3
"""Checks rendered Kubernetes manifests, offline; run by deploy/k8s/validate.sh.

Two layers, both on the output of `kubectl kustomize`:

1. Schema: every object is validated against the Kubernetes API's JSON
   schemas for each requested Kubernetes version, with kubernetes-validate
   (PyPI), whose wheel bundles the schemas generated from the upstream OpenAPI
   spec. Its "strict" schemas reject unknown fields. Unlike its CLI, which only
   warns, an object whose kind/apiVersion has no schema is an error here: a
   typo in `apiVersion` must not pass as "nothing to check".

2. Invariants the schema cannot express but the cluster would trip over at
   apply or run time: selectors that match their pod templates, Services and
   policies that select a pod, named target ports that exist, ConfigMaps and
   Secrets that are referenced but not rendered, `$(VAR)` in args with no env
   entry (Kubernetes leaves those unexpanded, silently), probe ports that no
   container opens, malformed resource quantities, Prometheus scrape
   annotations that name no container port (or a pod scraped twice, through
   its Service too), Prometheus rule ConfigMaps whose rules are malformed, and
   the project's own rules (non-root pods, CPU and memory requests and limits
   on every container, the learner annotated for scraping and the rules
   ConfigMap rendered beside it).

`--self-test` then re-checks deliberately broken copies of the same objects
and fails unless every breakage is caught, so a run also proves that the
checks are not vacuous.

Exit status: 0 when everything passes, 1 otherwise.
"""

import argparse
import base64
import copy
import re
import sys

import kubernetes_validate
import yaml

WORKLOAD_KINDS = {"Deployment", "StatefulSet", "DaemonSet", "Job"}
# https://kubernetes.io/docs/reference/kubernetes-api/common-definitions/quantity/
QUANTITY_RE = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+|[KMGTPE]i|[mkMGTPE])?$")
VAR_REF_RE = re.compile(r"(?<!\$)\$\(([A-Za-z_][A-Za-z0-9_.-]*)\)")
PLACEHOLDER_MARK = "REPLACE-ME"
SCRAPE = "prometheus.io/scrape"
# ConfigMaps with this label hold Prometheus rule files (one per data key).
RULES_LABEL = "bimrl.io/prometheus-rules"
# https://prometheus.io/docs/prometheus/latest/configuration/configuration/#duration
DURATION_RE = re.compile(r"^(\d+(ms|s|m|h|d|w|y))+$")
METRIC_NAME_RE = re.compile(r"^[a-zA-Z_:][a-zA-Z0-9_:]*$")


def load_objects(paths):
    """[(source, object)] for every non-empty YAML document of the files."""
    objects = []
    for path in paths:
        with open(path) as f:
            for doc in yaml.safe_load_all(f):
                if doc:
                    objects.append((path, doc))
    return objects


def describe(obj):
    meta = obj.get("metadata") or {}
    return f"{obj.get('kind', '?')}/{meta.get('name', '?')}"


def schema_errors(obj, k8s_versions):
    """Schema violations of one object, one message per version that rejects it."""
    errors = []
    for version in k8s_versions:
        try:
            kubernetes_validate.validate(obj, version, strict=True)
        except kubernetes_validate.ValidationError as err:
            path = ".".join(str(item) for item in err.path) or "<root>"
            errors.append(f"k8s {err.version}: {path}: {err.message}")
        except kubernetes_validate.SchemaNotFoundError as err:
            errors.append(f"k8s {version}: no schema: {err.message}")
        except kubernetes_validate.InvalidSchemaError as err:
            errors.append(f"k8s {version}: {err.message}")
    return errors


def pod_template(obj):
    if obj.get("kind") in WORKLOAD_KINDS:
        return (obj.get("spec") or {}).get("template") or {}
    return None


def selector_matches(match_labels, labels):
    return all(labels.get(key) == value for key, value in (match_labels or {}).items())


def all_containers(pod_spec):
    return (pod_spec.get("initContainers") or []) + (pod_spec.get("containers") or [])


def scraped(meta):
    return str(((meta or {}).get("annotations") or {}).get(SCRAPE)).lower() == "true"


def scrape_annotation_errors(template):
    """Messages for a pod template annotated prometheus.io/scrape: "true"."""
    annotations = (template.get("metadata") or {}).get("annotations") or {}
    errors = []
    ports = {p.get("containerPort") for c in all_containers(template.get("spec") or {})
             for p in c.get("ports") or []}
    port = annotations.get("prometheus.io/port")
    if port is None or not str(port).isdigit() or int(port) not in ports:
        errors.append(f"prometheus.io/port {port!r} is not a container port of the pod (ports: {sorted(ports)})")
    path = annotations.get("prometheus.io/path", "/metrics")
    if not str(path).startswith("/"):
        errors.append(f"prometheus.io/path {path!r} does not start with '/'")
    return errors


def rule_file_errors(text):
    """Messages for one Prometheus rule file (the structure `promtool check
    rules` checks, without parsing PromQL; deploy/test-compose.sh runs promtool)."""
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as err:
        return [f"not YAML: {err}"]
    if not isinstance(doc, dict) or not isinstance(doc.get("groups"), list) or not doc["groups"]:
        return ["no `groups:` list"]
    errors = []
    names = set()
    for group in doc["groups"]:
        name = (group or {}).get("name") if isinstance(group, dict) else None
        if not name or name in names:
            errors.append(f"group {name!r}: missing or duplicate name")
        names.add(name)
        rules = (group or {}).get("rules") if isinstance(group, dict) else None
        if not isinstance(rules, list) or not rules:
            errors.append(f"group {name!r}: no rules")
            continue
        for i, rule in enumerate(rules):
            rule = rule if isinstance(rule, dict) else {}
            where = f"group {name!r} rule {i} ({rule.get('record') or rule.get('alert')!r})"
            if ("record" in rule) == ("alert" in rule):
                errors.append(f"{where}: needs exactly one of record and alert")
            if not isinstance(rule.get("expr"), str) or not rule["expr"].strip():
                errors.append(f"{where}: has no expr")
            if "record" in rule and not METRIC_NAME_RE.match(str(rule["record"])):
                errors.append(f"{where}: record is not a valid metric name")
            if "for" in rule and ("alert" not in rule or not DURATION_RE.match(str(rule["for"]))):
                errors.append(f"{where}: for {rule['for']!r} is not a duration of an alert")
    return errors


def invariant_errors(objects):
    """[(object description, message)] for every broken cross-object rule."""
    errors = []
    rendered = {(o.get("kind"), (o.get("metadata") or {}).get("name")) for o in objects}
    templates = [(o, pod_template(o)) for o in objects if pod_template(o) is not None]
    rule_maps = [o for o in objects if o.get("kind") == "ConfigMap"
                 and ((o.get("metadata") or {}).get("labels") or {}).get(RULES_LABEL) == "true"]

    def pods_selected_by(match_labels):
        return [(o, t) for o, t in templates
                if selector_matches(match_labels, (t.get("metadata") or {}).get("labels") or {})]

    for obj in objects:
        name = describe(obj)
        kind = obj.get("kind")
        spec = obj.get("spec") or {}

        if kind in WORKLOAD_KINDS:
            template = pod_template(obj)
            labels = (template.get("metadata") or {}).get("labels") or {}
            match_labels = (spec.get("selector") or {}).get("matchLabels")
            if kind != "Job" and not match_labels:
                errors.append((name, "spec.selector.matchLabels is empty"))
            elif not selector_matches(match_labels, labels):
                errors.append((name, f"selector {match_labels} does not match template labels {labels}"))
            claim_names = {(c.get("metadata") or {}).get("name") for c in spec.get("volumeClaimTemplates") or []}
            errors.extend((name, msg) for msg in pod_spec_errors(template.get("spec") or {}, rendered, claim_names))
            for claim in spec.get("volumeClaimTemplates") or []:
                storage = (((claim.get("spec") or {}).get("resources") or {}).get("requests") or {}).get("storage")
                if storage is None or not QUANTITY_RE.match(str(storage)):
                    errors.append((name, f"volumeClaimTemplate {claim['metadata'].get('name')}: bad storage request {storage!r}"))
            if kind == "StatefulSet" and ("Service", spec.get("serviceName")) not in rendered:
                errors.append((name, f"serviceName {spec.get('serviceName')!r} is not a rendered Service"))
            if scraped(template.get("metadata")):
                errors.extend((name, msg) for msg in scrape_annotation_errors(template))
            # The project's rule: the learner is scraped, with its rules beside it.
            if kind == "StatefulSet" and (obj.get("metadata") or {}).get("name") == "learner":
                if not scraped(template.get("metadata")):
                    errors.append((name, f"the learner's pod template lacks {SCRAPE}: \"true\""))
                if not rule_maps:
                    errors.append((name, f"no ConfigMap labelled {RULES_LABEL}: \"true\" is rendered with the learner"))

        elif kind == "Service" and spec.get("selector"):
            selected = pods_selected_by(spec["selector"])
            if not selected:
                errors.append((name, f"selector {spec['selector']} matches no pod template"))
            port_names = {p.get("name") for _, t in selected
                          for c in all_containers(t.get("spec") or {}) for p in c.get("ports") or []}
            for port in spec.get("ports") or []:
                target = port.get("targetPort")
                if isinstance(target, str) and target not in port_names:
                    errors.append((name, f"targetPort {target!r} is no container port name of the selected pods"))
            if scraped(obj.get("metadata")) and any(scraped(t.get("metadata")) for _, t in selected):
                errors.append((name, f"{SCRAPE} on both the Service and its pods: the pods would be scraped twice"))

        elif kind == "ConfigMap" and ((obj.get("metadata") or {}).get("labels") or {}).get(RULES_LABEL) == "true":
            data = obj.get("data") or {}
            if not data:
                errors.append((name, "a Prometheus rules ConfigMap without data"))
            for key, text in data.items():
                errors.extend((name, f"rule file {key}: {msg}") for msg in rule_file_errors(text))

        elif kind in ("NetworkPolicy", "PodDisruptionBudget"):
            key = "podSelector" if kind == "NetworkPolicy" else "selector"
            match_labels = (spec.get(key) or {}).get("matchLabels")
            if match_labels is not None and not pods_selected_by(match_labels):
                errors.append((name, f"{key} {match_labels} matches no pod template"))
    return errors


def pod_spec_errors(pod_spec, rendered, claim_names):
    """Messages for one pod spec: references, env expansion, probes, resources, non-root.

    `claim_names` are the StatefulSet's volumeClaimTemplates, which pods may
    mount like volumes.
    """
    errors = []
    pod_security = pod_spec.get("securityContext") or {}
    for volume in pod_spec.get("volumes") or []:
        if "configMap" in volume and ("ConfigMap", volume["configMap"].get("name")) not in rendered:
            errors.append(f"volume {volume['name']}: ConfigMap {volume['configMap'].get('name')!r} is not rendered")
        if "secret" in volume and ("Secret", volume["secret"].get("secretName")) not in rendered:
            errors.append(f"volume {volume['name']}: Secret {volume['secret'].get('secretName')!r} is not rendered")
    volume_names = {v.get("name") for v in pod_spec.get("volumes") or []} | claim_names
    for container in all_containers(pod_spec):
        where = f"container {container.get('name')}"
        env_names = {e.get("name") for e in container.get("env") or []}
        for env in container.get("env") or []:
            value_from = env.get("valueFrom") or {}
            for ref_kind, ref_key in (("ConfigMap", "configMapKeyRef"), ("Secret", "secretKeyRef")):
                ref = value_from.get(ref_key)
                if ref and not ref.get("optional") and (ref_kind, ref.get("name")) not in rendered:
                    errors.append(f"{where}: env {env['name']}: {ref_kind} {ref.get('name')!r} is not rendered")
        for arg in (container.get("command") or []) + (container.get("args") or []):
            for var in VAR_REF_RE.findall(str(arg)):
                if var not in env_names:
                    errors.append(f"{where}: argument {arg!r} uses $({var}), which no env entry defines")
        for mount in container.get("volumeMounts") or []:
            if mount.get("name") not in volume_names:
                errors.append(f"{where}: volumeMount {mount.get('name')!r} names no volume")
        open_ports = {p.get("containerPort") for p in container.get("ports") or []}
        port_names = {p.get("name") for p in container.get("ports") or []}
        for probe_name in ("startupProbe", "readinessProbe", "livenessProbe"):
            probe = container.get(probe_name) or {}
            for action in ("grpc", "httpGet", "tcpSocket"):
                port = (probe.get(action) or {}).get("port")
                if port is not None and port not in open_ports and port not in port_names:
                    errors.append(f"{where}: {probe_name}.{action}.port {port!r} is not a port of the container")
        resources = container.get("resources") or {}
        for section in ("requests", "limits"):
            values = resources.get(section) or {}
            for resource in ("cpu", "memory"):
                if resource not in values:
                    errors.append(f"{where}: resources.{section}.{resource} is missing")
            for resource, value in values.items():
                if not QUANTITY_RE.match(str(value)):
                    errors.append(f"{where}: resources.{section}.{resource}: {value!r} is not a quantity")
        security = container.get("securityContext") or {}
        run_as_non_root = security.get("runAsNonRoot", pod_security.get("runAsNonRoot"))
        run_as_user = security.get("runAsUser", pod_security.get("runAsUser"))
        if run_as_non_root is not True or run_as_user in (None, 0):
            errors.append(f"{where}: must run as non-root (runAsNonRoot: true and a non-zero runAsUser)")
    return errors


def placeholder_warnings(objects):
    """Secrets that still hold the committed placeholder token (not an error:
    the base and the local overlay are meant to render with it)."""
    warnings = []
    for source, obj in objects:
        if obj.get("kind") != "Secret":
            continue
        for key, value in (obj.get("data") or {}).items():
            if PLACEHOLDER_MARK in base64.b64decode(value).decode(errors="replace"):
                warnings.append(f"{source}: {describe(obj)}: {key} is still the placeholder "
                                "from deploy/k8s/base/auth.env: replace it before a real deployment")
    return warnings


def check(objects, k8s_versions, quiet=False):
    """Every error in the (source, object) pairs, each also printed."""
    errors = []
    by_source = {}
    for source, obj in objects:
        by_source.setdefault(source, []).append(obj)
        errors.extend(f"{source}: {describe(obj)}: {msg}" for msg in schema_errors(obj, k8s_versions))
    for source, source_objects in by_source.items():
        errors.extend(f"{source}: {name}: {msg}" for name, msg in invariant_errors(source_objects))
        if not quiet:
            print(f"checked {source}: {len(source_objects)} objects "
                  f"({', '.join(describe(o) for o in source_objects)})")
    for error in errors:
        print(f"ERROR {error}")
    return errors


# Deliberate breakages for --self-test. Each takes the objects, breaks one of
# them in place and returns False when there is nothing of that kind to break.
# BREAKAGES pairs each with a piece of the error message that must appear, so
# that a breakage counts as caught only by the check meant to catch it.
def _first(objects, kind):
    return next((obj for _, obj in objects if obj.get("kind") == kind), None)


def _first_container(objects, kind):
    obj = _first(objects, kind)
    return obj["spec"]["template"]["spec"]["containers"][0] if obj else None


def break_port_type(objects):
    container = _first_container(objects, "StatefulSet")
    if not container or not container.get("ports"):
        return False
    container["ports"][0]["containerPort"] = "50051"
    return True


def break_container_field(objects):
    container = _first_container(objects, "Deployment")
    if not container:
        return False
    container["imagePullPolicyy"] = "Always"
    return True


def break_spec_field(objects):
    obj = _first(objects, "StatefulSet")
    if not obj:
        return False
    obj["spec"]["replica"] = obj["spec"].pop("replicas", 1)
    return True


def break_required_field(objects):
    container = _first_container(objects, "Deployment")
    if not container:
        return False
    del container["name"]
    return True


def break_api_version(objects):
    obj = _first(objects, "Deployment")
    if not obj:
        return False
    obj["apiVersion"] = "apps/v1beta3"
    return True


def break_selector(objects):
    obj = _first(objects, "Deployment")
    if not obj:
        return False
    obj["spec"]["selector"]["matchLabels"]["app.kubernetes.io/component"] = "nobody"
    return True


def break_env_reference(objects):
    container = _first_container(objects, "Deployment")
    if not container:
        return False
    container.setdefault("args", []).append("--threads=$(BIMRL_NO_SUCH_VAR)")
    return True


def break_quantity(objects):
    container = _first_container(objects, "StatefulSet")
    if not container:
        return False
    container.setdefault("resources", {}).setdefault("limits", {})["memory"] = "16GB"
    return True


def break_non_root(objects):
    obj = _first(objects, "Deployment")
    if not obj:
        return False
    obj["spec"]["template"]["spec"].setdefault("securityContext", {})["runAsNonRoot"] = False
    return True


def break_config_reference(objects):
    obj = _first(objects, "StatefulSet")
    if not obj:
        return False
    volumes = [v for v in obj["spec"]["template"]["spec"].get("volumes") or [] if "configMap" in v]
    if not volumes:
        return False
    volumes[0]["configMap"]["name"] = "bimrl-config-typo"
    return True


def break_scrape_port(objects):
    obj = _first(objects, "StatefulSet")
    annotations = ((obj or {}).get("spec", {}).get("template", {}).get("metadata") or {}).get("annotations")
    if not annotations or SCRAPE not in annotations:
        return False
    annotations["prometheus.io/port"] = "9091"
    return True


def break_rules(objects):
    obj = next((o for _, o in objects if o.get("kind") == "ConfigMap"
                and ((o.get("metadata") or {}).get("labels") or {}).get(RULES_LABEL) == "true"), None)
    if not obj or not obj.get("data"):
        return False
    key = next(iter(obj["data"]))
    doc = yaml.safe_load(obj["data"][key])
    del doc["groups"][0]["rules"][0]["expr"]
    obj["data"][key] = yaml.safe_dump(doc)
    return True


BREAKAGES = [
    ('a string where an integer belongs (containerPort: "50051")', break_port_type,
     "'50051' is not of type 'integer'"),
    ("an unknown field in a container (imagePullPolicyy)", break_container_field,
     "('imagePullPolicyy' was unexpected)"),
    ("an unknown field in a workload spec (replica instead of replicas)", break_spec_field,
     "('replica' was unexpected)"),
    ("a missing required field (a container without a name)", break_required_field,
     "'name' is a required property"),
    ("an apiVersion with no schema (apps/v1beta3 Deployment)", break_api_version,
     "no schema: Couldn't find schema for kind Deployment with api version apps/v1beta3"),
    ("a selector that misses its pod template", break_selector,
     "does not match template labels"),
    ("an argument that expands an undefined env variable", break_env_reference,
     "uses $(BIMRL_NO_SUCH_VAR), which no env entry defines"),
    ("a malformed memory limit (16GB)", break_quantity,
     "resources.limits.memory: '16GB' is not a quantity"),
    ("a pod allowed to run as root", break_non_root,
     "must run as non-root"),
    ("a volume naming a ConfigMap that is not rendered", break_config_reference,
     "ConfigMap 'bimrl-config-typo' is not rendered"),
    ("a scrape annotation naming a port the pod does not open", break_scrape_port,
     "prometheus.io/port '9091' is not a container port"),
    ("a Prometheus rule without an expression", break_rules,
     "has no expr"),
]


def self_test(objects, k8s_versions):
    """0 when every breakage is caught, else the number that slipped through."""
    n_missed = 0
    for what, breakage, expected in BREAKAGES:
        broken = copy.deepcopy(objects)
        if not breakage(broken):
            n_missed += 1
            print(f"SELF-TEST FAIL {what}: nothing to break in these objects")
            continue
        print(f"SELF-TEST inject {what}:")
        errors = check(broken, k8s_versions, quiet=True)
        if not any(expected in error for error in errors):
            n_missed += 1
            print(f"SELF-TEST FAIL: no error says {expected!r}")
        else:
            print(f"SELF-TEST ok: caught ({len(errors)} error(s) above)")
    return n_missed


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="rendered multi-document YAML files")
    parser.add_argument("--k8s-version", action="append", required=True,
                        help="Kubernetes version to validate against (repeatable), e.g. 1.27")
    parser.add_argument("--self-test", action="store_true",
                        help="also check broken copies and fail unless each breakage is caught")
    args = parser.parse_args()

    objects = load_objects(args.files)
    if not objects:
        print("ERROR no objects in " + " ".join(args.files))
        return 1
    print(f"kubernetes-validate {kubernetes_validate.__version__}, strict schemas for "
          f"Kubernetes {', '.join(args.k8s_version)}")
    errors = check(objects, args.k8s_version)
    for warning in placeholder_warnings(objects):
        print(f"WARN {warning}")
    if errors:
        print(f"FAILED: {len(errors)} error(s)")
        return 1
    print(f"OK: {len(objects)} objects valid")
    if args.self_test:
        n_missed = self_test(objects, args.k8s_version)
        if n_missed:
            print(f"SELF-TEST FAILED: {n_missed} breakage(s) not caught")
            return 1
        print(f"SELF-TEST OK: all {len(BREAKAGES)} injected breakages caught")
    return 0


if __name__ == "__main__":
    sys.exit(main())
