#!/usr/bin/env bash
# Regenerates diffpolicy_client/_proto from proto/diffpolicy/v1/policy.proto (needs grpcio-tools).
# The generated files are committed so that installing the client needs no code generator.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
PY="${PY:-python3}"
"$PY" -m grpc_tools.protoc -I ../../proto/diffpolicy/v1 --python_out=diffpolicy_client/_proto \
  --pyi_out=diffpolicy_client/_proto --grpc_python_out=diffpolicy_client/_proto ../../proto/diffpolicy/v1/policy.proto
# grpc_tools writes an absolute import; the stubs live inside our package.
sed -i 's/^import policy_pb2 as policy__pb2$/from . import policy_pb2 as policy__pb2/' diffpolicy_client/_proto/policy_pb2_grpc.py
