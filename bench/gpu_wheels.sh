#!/usr/bin/env bash
# The wheels the GPU machine's image lacks for the session (/work/.library/device's package list has
# torch, numpy, opencv, onnx, onnxruntime, pyyaml, tqdm, tensorboard, but no pydantic): run here,
# where PyPI is reachable, before the device call; `.whl/` then travels in the call's `carry`, and
# bench/gpu_session.sh installs it there. Versions are the runtime lock's; Python is the image's (3.12).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON_VERSION=${PYTHON_VERSION:-3.12}
WANT=(pydantic pydantic-core pydantic-settings annotated-types typing-inspection python-dotenv)
mkdir -p .whl
for name in "${WANT[@]}"; do
    version=$(grep -m1 -i "^${name}==" requirements/runtime.txt | sed 's/ .*//; s/.*==//')
    python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version "$PYTHON_VERSION" \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 -d .whl "${name}==${version}"
done
ls -la .whl
