"""Contracts: what the gateway and the stages agree on, and nothing else.

* :mod:`services.contracts.stages` - the stage names, statuses, the values each stage returns and
  the protocol each stage implements;
* :mod:`services.contracts.options` - the options of a localization request (one model for REST
  query parameters, REST JSON and the gRPC message);
* :mod:`services.contracts.results` - the cascade's answer;
* :mod:`services.contracts.wire` - the contract values as protobuf messages.

numpy, pydantic and the generated protobuf code only: importing a contract never loads a model.
"""
