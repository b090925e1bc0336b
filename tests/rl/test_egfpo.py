"""EG-FPO pieces against hand-computed values and torch.distributions."""

from __future__ import annotations

import math

import pytest
import torch
from cosfly_policy.rl.egfpo import (
    EGFPOConfig,
    RewardConfig,
    approx_kl,
    box_iou,
    broadcast_advantages,
    clipped_surrogate,
    egfpo_loss,
    gaussian_log_prob,
    group_advantages,
    policy_ratio,
    step_reward,
)

torch.set_num_threads(1)


def test_group_advantages_by_hand():
    # mean 3, population std sqrt((4 + 1 + 0 + 9) / 4) = sqrt(3.5)
    adv = group_advantages(torch.tensor([1.0, 2.0, 3.0, 6.0]), eps=0.0)
    expected = torch.tensor([-2.0, -1.0, 0.0, 3.0], dtype=torch.float64) / math.sqrt(3.5)
    torch.testing.assert_close(adv, expected)
    # eps sits in the denominator
    adv_eps = group_advantages(torch.tensor([0.0, 2.0]), eps=0.5)
    torch.testing.assert_close(adv_eps, torch.tensor([-1 / 1.5, 1 / 1.5], dtype=torch.float64))


def test_equal_returns_and_single_members_give_exact_zeros():
    for returns in ([0.1, 0.1, 0.1], [-7.3] * 5, [4.2]):
        adv = group_advantages(torch.tensor(returns), eps=1e-12)
        assert torch.equal(adv, torch.zeros(len(returns), dtype=torch.float64))


def test_non_finite_returns_give_nan_advantages():
    adv = group_advantages(torch.tensor([1.0, float("nan"), 2.0]))
    assert torch.isnan(adv).all()
    assert torch.isnan(group_advantages(torch.tensor([1.0, float("inf")]))).all()


def test_broadcast_over_steps():
    out = broadcast_advantages(torch.tensor([1.0, -2.0, 0.5]), [2, 1, 3])
    assert out.tolist() == [1.0, 1.0, -2.0, 0.5, 0.5, 0.5]


@pytest.mark.parametrize("sigma", [0.1, 0.37, torch.tensor([0.1, 0.2, 0.3, 0.4])])
def test_gaussian_log_prob_matches_torch_distributions(sigma):
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(5, 8, 4, generator=g)
    action = mean + 0.3 * torch.randn(5, 8, 4, generator=g)
    ref = torch.distributions.Normal(mean, torch.as_tensor(sigma)).log_prob(action).sum((1, 2))
    torch.testing.assert_close(gaussian_log_prob(action, mean, sigma), ref)


def test_log_prob_gradient_flows_to_the_mean():
    mean = torch.zeros(1, 2, 2, requires_grad=True)
    action = torch.ones(1, 2, 2)
    gaussian_log_prob(action, mean, 0.5).sum().backward()
    # d/dmu of -0.5 ((a - mu) / s)^2 = (a - mu) / s^2 = 4
    assert torch.allclose(mean.grad, torch.full((1, 2, 2), 4.0))


def test_ratio_is_exp_of_log_difference():
    new, old = torch.tensor([0.0, -1.0, 2.0]), torch.tensor([0.0, 0.0, 1.5])
    torch.testing.assert_close(
        policy_ratio(new, old), torch.tensor([1.0, math.exp(-1), math.exp(0.5)])
    )


def test_clipped_surrogate_with_dual_clip_by_hand():
    ratio = torch.tensor([0.5, 1.0, 1.5, 0.5, 1.5, 5.0])
    adv = torch.tensor([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
    obj, clipped = clipped_surrogate(ratio, adv, clip=0.2, dual_clip=3.0)
    # A>0: min(rA, clip(r)A) = 0.5, 1.0, 1.2 (clipped at 1 + delta)
    # A<0: min(-0.5, -0.8) = -0.8 (clipped), min(-1.5, -1.2) = -1.5,
    #      min(-5, -1.2) = -5 -> dual clip floor c A = -3
    assert obj.tolist() == pytest.approx([0.5, 1.0, 1.2, -0.8, -1.5, -3.0])
    assert clipped.tolist() == [False, False, True, True, False, True]
    obj_no_dual, _ = clipped_surrogate(ratio, adv, clip=0.2, dual_clip=0.0)
    assert obj_no_dual.tolist() == pytest.approx([0.5, 1.0, 1.2, -0.8, -1.5, -5.0])
    with pytest.raises(ValueError):
        clipped_surrogate(ratio, adv, dual_clip=0.5)


def test_dual_clip_stops_the_gradient_of_a_runaway_negative_step():
    log_ratio = torch.tensor([math.log(5.0), math.log(1.1)], requires_grad=True)
    out = egfpo_loss(log_ratio, torch.zeros(2), torch.tensor([-1.0, -1.0]), torch.ones(2))
    out.loss.backward()
    # step 0 sits on the c*A floor (no gradient); step 1: d(-(r A)/2)/dlogr = r/2 = 0.55
    assert log_ratio.grad.tolist() == pytest.approx([0.0, 0.55])
    assert out.clip_fraction == pytest.approx(0.5)


def test_approx_kl_ignores_expert_steps():
    new = torch.tensor([0.1, -0.2, -30.0])
    old = torch.tensor([0.0, 0.0, 0.0])
    online = torch.tensor([True, True, False])  # the last step is the expert anchor's
    lr = torch.tensor([0.1, -0.2])
    expected = (lr.exp() - 1 - lr).mean()
    torch.testing.assert_close(approx_kl(new, old, online), expected)
    out = egfpo_loss(new, old, torch.zeros(3), online, EGFPOConfig())
    assert out.approx_kl == pytest.approx(float(expected))
    assert float(approx_kl(new, old, torch.zeros(3, dtype=torch.bool))) == 0.0


def test_box_iou_by_hand():
    a = torch.tensor([0.0, 0.0, 10.0, 10.0])
    assert float(box_iou(a, a)) == pytest.approx(1.0)
    assert float(box_iou(a, torch.tensor([5.0, 0.0, 15.0, 10.0]))) == pytest.approx(50 / 150)
    assert float(box_iou(a, torch.tensor([20.0, 20.0, 30.0, 30.0]))) == 0.0
    assert float(box_iou(a, torch.zeros(4))) == 0.0  # target not in view


def test_step_reward_by_hand():
    cfg = RewardConfig(collision_penalty=-10.0, success_bonus=4.0)
    assert float(step_reward(28.0, 1.0, cfg=cfg)) == pytest.approx(0.5)
    assert float(step_reward(42.0, 0.5, cfg=cfg)) == pytest.approx(-0.5 + 0.25)
    assert float(step_reward(14.0, 0.0, collision=True, cfg=cfg)) == pytest.approx(-0.5 - 10.0)
    assert float(step_reward(28.0, 0.0, success=True, cfg=cfg)) == pytest.approx(4.0)
