"""Python client for the diffpolicy policy server (`diffpolicy serve`).

    from diffpolicy_client import Client
    c = Client("127.0.0.1:50051")
    print(c.info())
    c.reset()
    action = c.act({"observation.state": state, "observation.image": rgb_hwc_uint8})

The wire protocol is proto/diffpolicy/v1/policy.proto in the diffpolicy repository.
"""
from .client import Client, PolicyError

__all__ = ["Client", "PolicyError"]
