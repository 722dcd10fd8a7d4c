"""Generated protobuf and gRPC code of radarmap.v1 (do not edit: gen_protos.py)."""
