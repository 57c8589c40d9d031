"""The shipped policies: ``lalo.default_policy()`` finds a loadable export; bad names are named."""
import pytest
import torch

import lalo
from lalo.policies import DEFAULT_POLICY, available_policies, default_policy


def test_default_policy_loads_and_acts():
    path = lalo.default_policy()
    assert path.name == DEFAULT_POLICY and DEFAULT_POLICY in available_policies()
    policy = lalo.load_exported_policy(path)
    assert policy.input_dim == policy.history_length * policy.frame_dim
    actions = policy(torch.zeros(2, policy.input_dim))
    assert actions.shape == (2, 12) and torch.isfinite(actions).all()


def test_unknown_policy_is_named():
    with pytest.raises(FileNotFoundError, match="no-such-policy.*known"):
        default_policy("no-such-policy")


@pytest.mark.parametrize("name", available_policies())
def test_every_shipped_policy_loads_and_acts(name):
    policy = lalo.load_exported_policy(default_policy(name))
    actions = policy(torch.zeros(2, policy.input_dim))
    assert actions.shape == (2, 12) and torch.isfinite(actions).all()
