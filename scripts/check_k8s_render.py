#!/usr/bin/env python3
"""Semantic checks on rendered kustomize output (schemas are kubernetes-validate's job).

    check_k8s_render.py RENDERED.yaml [NAME]

Checks what a schema cannot: every sensloc Deployment has the probes, resources and hardening the
deploy README promises; Services, HPAs, PDBs and Ingresses point at objects that exist in the
same render, by selector or name and port; the grace period covers preStop + the server's drain.
Prints one line per problem and exits 1 if there is any.
"""
import re
import sys

import yaml

try:  # tomllib is in the standard library from Python 3.11
    import tomllib
except ImportError:  # pragma: no cover
    tomllib = None


def main(path: str, name: str) -> int:
    with open(path) as f:
        docs = [d for d in yaml.safe_load_all(f) if d]
    errs: list[str] = []
    by_kind: dict[str, list[dict]] = {}
    for d in docs:
        by_kind.setdefault(d.get("kind", "?"), []).append(d)

    def err(obj: dict, msg: str) -> None:
        errs.append(f"{name}: {obj.get('kind')}/{obj.get('metadata', {}).get('name')}: {msg}")

    configmaps = {c["metadata"]["name"]: c for c in by_kind.get("ConfigMap", [])}
    deployments = by_kind.get("Deployment", [])
    if not deployments:
        errs.append(f"{name}: no Deployment rendered")
    for dep in deployments:
        spec = dep["spec"]
        pod = spec["template"]["spec"]
        labels = spec["template"]["metadata"].get("labels", {})
        sel = spec["selector"].get("matchLabels", {})
        if any(labels.get(k) != v for k, v in sel.items()):
            err(dep, "selector does not match the pod template labels")
        psc = pod.get("securityContext", {})
        if psc.get("runAsNonRoot") is not True:
            err(dep, "pod securityContext.runAsNonRoot must be true")
        if psc.get("seccompProfile", {}).get("type") != "RuntimeDefault":
            err(dep, "pod seccompProfile must be RuntimeDefault")
        if pod.get("automountServiceAccountToken") is not False:
            err(dep, "automountServiceAccountToken must be false (the server needs no API access)")
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        for c in pod.get("initContainers", []) + pod["containers"]:
            csc = c.get("securityContext", {})
            if csc.get("readOnlyRootFilesystem") is not True:
                err(dep, f"container {c['name']}: readOnlyRootFilesystem must be true")
            if csc.get("allowPrivilegeEscalation") is not False:
                err(dep, f"container {c['name']}: allowPrivilegeEscalation must be false")
            if "ALL" not in csc.get("capabilities", {}).get("drop", []):
                err(dep, f"container {c['name']}: capabilities must drop ALL")
            res = c.get("resources", {})
            for kind in ("requests", "limits"):
                for r in ("cpu", "memory"):
                    if r not in res.get(kind, {}):
                        err(dep, f"container {c['name']}: resources.{kind}.{r} missing")
            for m in c.get("volumeMounts", []):
                if m["name"] not in volumes:
                    err(dep, f"container {c['name']}: volumeMount {m['name']} has no volume")
        server = [c for c in pod["containers"] if c["name"] == "sensloc"]
        if len(server) != 1:
            err(dep, "expected one container named sensloc")
            continue
        c = server[0]
        ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
        if set(ports) != {"http", "grpc"}:
            err(dep, f"ports must be named http and grpc, got {sorted(ports)}")
        for probe, path in (("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")):
            got = c.get(probe, {}).get("httpGet", {}).get("path")
            if got != path:
                err(dep, f"{probe} must GET {path}, got {got}")
        if not any(m["mountPath"] == "/maps" for m in c.get("volumeMounts", [])) and "initContainers" in pod:
            err(dep, "initContainers present but /maps is not mounted in the server")
        # The server's config: ports and drain timeout must fit the pod spec.
        cfg_vol = next((v for v in volumes.values() if "configMap" in v and
                        any(m["name"] == v["name"] and m["mountPath"] == "/etc/sensloc" for m in c.get("volumeMounts", []))), None)
        cfg_map = configmaps.get(cfg_vol["configMap"]["name"]) if cfg_vol else None
        if cfg_map is None:
            err(dep, "no ConfigMap mounted at /etc/sensloc (the server's config)")
        elif tomllib is not None:
            toml = tomllib.loads(cfg_map["data"]["sensloc.toml"])
            for key, port_name in (("http_addr", "http"), ("grpc_addr", "grpc")):
                port = int(str(toml.get(key, ":0")).rsplit(":", 1)[1])
                if ports.get(port_name) != port:
                    err(dep, f"config {key}={toml.get(key)} but containerPort {port_name}={ports.get(port_name)}")
            pre = c.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
            pre_s = float(pre[-1]) if len(pre) == 2 and pre[0] == "sleep" else 0.0
            grace = pod.get("terminationGracePeriodSeconds", 30)
            drain = float(toml.get("drain_timeout_s", 30.0))
            delay = float(toml.get("shutdown_delay_s", 0.0))
            if grace <= pre_s + delay + drain:
                err(dep, f"terminationGracePeriodSeconds {grace} <= preStop {pre_s} + shutdown_delay_s {delay} + drain_timeout_s {drain}: SIGKILL would cut the drain")
            # Both secrets come from a Secret volume. The fusion key must be shared: with a key
            # per replica (the server's default) an HTTP sequence fails whenever the Service
            # sends its next frame to another pod.
            secret_vols = {v["name"] for v in pod.get("volumes", []) if "secret" in v}
            for key in ("api_keys_file", "fusion_secret_file"):
                path = toml.get(key)
                mount = next((m for m in c.get("volumeMounts", []) if path and path.startswith(m["mountPath"].rstrip("/") + "/")), None)
                if not path:
                    err(dep, f"config sets no {key}")
                elif mount is None:
                    err(dep, f"{key} {path} is not under any volumeMount")
                elif mount["name"] not in secret_vols:
                    err(dep, f"{key} {path} is mounted from volume {mount['name']}, which is not a Secret")

    def pods_selected(selector: dict) -> list[str]:
        out = []
        for dep in deployments:
            labels = dep["spec"]["template"]["metadata"].get("labels", {})
            if selector and all(labels.get(k) == v for k, v in selector.items()):
                out.append(dep["metadata"]["name"])
        return out

    services = {}
    for svc in by_kind.get("Service", []):
        services[svc["metadata"]["name"]] = svc
        hit = pods_selected(svc["spec"].get("selector", {}))
        if len(hit) != 1:
            err(svc, f"selector matches {len(hit)} Deployments {hit}, expected exactly 1")
    for pdb in by_kind.get("PodDisruptionBudget", []):
        hit = pods_selected(pdb["spec"]["selector"].get("matchLabels", {}))
        if len(hit) != 1:
            err(pdb, f"selector matches {len(hit)} Deployments {hit}, expected exactly 1")
    dep_names = {d["metadata"]["name"] for d in deployments}
    for hpa in by_kind.get("HorizontalPodAutoscaler", []):
        ref = hpa["spec"]["scaleTargetRef"]
        if ref.get("kind") != "Deployment" or ref.get("name") not in dep_names:
            err(hpa, f"scaleTargetRef {ref.get('kind')}/{ref.get('name')} is not a rendered Deployment")
        if not any(m.get("resource", {}).get("name") == "cpu" for m in hpa["spec"].get("metrics", [])):
            err(hpa, "no CPU metric")
    for ing in by_kind.get("Ingress", []):
        for rule in ing["spec"].get("rules", []):
            for p in rule.get("http", {}).get("paths", []):
                b = p["backend"]["service"]
                svc = services.get(b["name"])
                if svc is None:
                    err(ing, f"path {p['path']} → Service {b['name']} is not rendered")
                    continue
                names = {sp["name"] for sp in svc["spec"]["ports"]}
                if b["port"].get("name") not in names:
                    err(ing, f"path {p['path']} → port {b['port']} not in Service {b['name']} ports {sorted(names)}")
                m = re.fullmatch(r"/v1/maps/([a-z0-9_-]{1,64})", p["path"])
                if rule.get("host", "").startswith("api.") and not m:
                    err(ing, f"HTTP path {p['path']} is not a map-addressed prefix /v1/maps/{{id}}")
    for e in errs:
        print(e)
    return 1 if errs else 0


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], sys.argv[2] if len(sys.argv) == 3 else sys.argv[1]))
