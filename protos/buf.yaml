# Buf configuration of the radarmap protobuf API (module root: this folder).
# Lint: `buf lint protos` (from the repository root) or `buf lint` here.
version: v2
modules:
  - path: .
lint:
  use:
    - STANDARD
    - COMMENTS
breaking:
  use:
    - FILE
