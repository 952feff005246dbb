#!/usr/bin/env bash
# The project's whole test suite, as CI runs it on a fresh machine:
#   1. Python packages for the fixture scripts, the peer and the decode check;
#   2. the harl binary, then the public Python mcap reader decoding harl's output
#      (full and sidecar) and comparing every label with the Python peer; the label
#      channel as a ROS 2 message decoded by mcap-ros2-support and rosbags; the
#      verbatim chunk copy on logs of every chunk layout, read back by the Python and
#      the TypeScript (@mcap/core, installed by npm) readers; `harl quality` against
#      an independent recount from the simulator's logs; `--annotate`'s boxes against
#      an independent reading of the maps (scipy); `harl report`'s page rendered in
#      headless Chromium (a screenshot left in target/test-artifacts/); the Kubernetes
#      manifests against the Kubernetes schemas, offline; the Ray driver on a local Ray
#      cluster with one worker killed mid-run, over an S3 bucket; object storage against
#      moto_server (multipart, abort, missing, refused, throttled, batch, SIGTERM);
#   3. the tiny UNet through harl (tract) against onnxruntime on the same frames;
#   4. cargo test: the model tests with the onnxruntime engine (the wheel's library);
#      unit tests and the integration tests on the fixture logs; the trainer's crate.
set -euo pipefail
cd "$(dirname "$0")/.."

python3 -m pip install --quiet --disable-pip-version-check -r tools/requirements.txt
if ! command -v node > /dev/null; then
  echo "test.sh: Node.js is needed for the TypeScript MCAP reader; installing it"
  (apt-get update -qq && apt-get install -y -qq nodejs npm) > /dev/null
fi
(cd tests/ts && npm ci --silent --no-audit --no-fund)
if ! command -v chromium > /dev/null; then
  echo "test.sh: Chromium is needed to render harl report's page; installing Debian's package"
  (apt-get update -qq && apt-get install -y -qq chromium) > /dev/null
fi

cargo build --locked --features cloud --bin harl
harl=target/debug/harl
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

python3 -m unittest discover -s tests/python
for log in crossing variants; do
  "$harl" label "fixtures/$log.mcap" -o "$out/$log.mcap" --quiet
  python3 tests/python/check_output.py "fixtures/$log.mcap" "$out/$log.mcap"
  "$harl" label "fixtures/$log.mcap" -o "$out/$log.sidecar.mcap" --sidecar --quiet
  python3 tests/python/check_output.py "fixtures/$log.mcap" "$out/$log.sidecar.mcap" --sidecar
  "$harl" label "fixtures/$log.mcap" -o "$out/$log.cdr.mcap" --label-encoding cdr --quiet
  python3 tests/python/check_ros2_output.py "$out/$log.mcap" "$out/$log.cdr.mcap"
done
python3 tests/python/check_verbatim.py "$harl"
python3 tests/python/check_quality.py "$harl"
python3 tests/python/check_annotations.py "$harl"
python3 tests/python/check_flag_sensitivity.py "$harl"
python3 tests/python/check_report.py "$harl" target/test-artifacts/report.png
python3 tests/python/check_deploy.py
python3 tests/python/check_s3.py "$harl"
python3 tests/python/check_ray.py "$harl"

for log in crossing variants; do
  "$harl" label "fixtures/$log.mcap" -o "$out/$log.model.mcap" --quiet \
    --model fixtures/models/unet_tiny.onnx --prefer-model --write-semantic
  python3 tools/ort_peer.py agree fixtures/models/unet_tiny.onnx "fixtures/$log.mcap" "$out/$log.model.mcap"
done

ort_lib=$(python3 -c 'import glob, os, onnxruntime; print((glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so.*")) or [""])[0])')
if [ -n "$ort_lib" ]; then
  ORT_DYLIB_PATH="$ort_lib" cargo test --locked --features cloud --test tests model
else
  echo "onnxruntime's shared library was not found: the onnxruntime engine is not tested"
fi
cargo test --locked --features cloud
cargo test --locked -p harl-train --features harl/cloud
