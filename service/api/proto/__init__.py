"""The KServe v2 gRPC protocol: kserve_v2.proto and the messages generated from it (make setup)."""
