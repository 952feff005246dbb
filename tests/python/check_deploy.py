#!/usr/bin/env python3
"""CI check of deploy/kubernetes/ offline: every manifest validates strictly against
the Kubernetes 1.37 schemas (kubernetes-validate, no cluster), and the Indexed Job
matches harl batch's contract (README "Batch runs"): Indexed completion mode, the shard
count in HARL_SHARD_COUNT equal to `completions`, restartPolicy Never, and a pod
failure policy that fails the job on exit 2, fails the index on 3, counts 75 as a
retry and ignores disruptions. Exit 0, or 1 naming what is wrong.
"""

import glob
import os
import sys

import kubernetes_validate
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
VERSION = "1.37.0"


def main():
    fails = []
    files = sorted(glob.glob(os.path.join(ROOT, "deploy", "kubernetes", "*.yaml")))
    if not files:
        fails.append("no manifests under deploy/kubernetes")
    jobs = []
    for path in files:
        with open(path) as f:
            for doc in yaml.safe_load_all(f):
                try:
                    kubernetes_validate.validate(doc, VERSION, strict=True)
                except kubernetes_validate.ValidationError as e:
                    fails.append(f"{os.path.basename(path)}: {doc.get('kind')}: {e.message}")
                if doc.get("kind") == "Job":
                    jobs.append(doc)
    for job in jobs:
        spec, pod = job["spec"], job["spec"]["template"]["spec"]
        name = job["metadata"]["name"]
        if spec.get("completionMode") != "Indexed":
            fails.append(f"{name}: not an Indexed Job")
        if pod.get("restartPolicy") != "Never":
            fails.append(f"{name}: a pod failure policy needs restartPolicy Never")
        harl = next(c for c in pod["containers"] if c["name"] == "harl")
        env = {e["name"]: e.get("value") for e in harl.get("env", [])}
        if env.get("HARL_SHARD_COUNT") != str(spec.get("completions")):
            fails.append(f"{name}: HARL_SHARD_COUNT {env.get('HARL_SHARD_COUNT')} != completions {spec.get('completions')}")
        if harl.get("args", [None])[0] != "batch":
            fails.append(f"{name}: the container does not run `harl batch`")
        rules = {}
        for r in spec.get("podFailurePolicy", {}).get("rules", []):
            if r["action"] not in ("FailJob", "FailIndex", "Ignore", "Count"):
                fails.append(f"{name}: unknown action {r['action']}")
            for code in r.get("onExitCodes", {}).get("values", []):
                rules[code] = r["action"]
            for cond in r.get("onPodConditions", []):
                rules[cond["type"]] = r["action"]
        want = {2: "FailJob", 3: "FailIndex", 75: "Count", "DisruptionTarget": "Ignore"}
        if rules != want:
            fails.append(f"{name}: pod failure policy {rules}, expected {want}")
        if "backoffLimitPerIndex" not in spec:
            fails.append(f"{name}: no backoffLimitPerIndex (a failed shard would fail the job)")
    print(f"check_deploy: {len(files)} files, {len(jobs)} jobs checked against Kubernetes {VERSION}")
    for f in fails:
        print("FAIL", f)
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
