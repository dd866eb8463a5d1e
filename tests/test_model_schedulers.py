"""forcediff's DDPM/DDIM against diffusers (the oracle), with the oracle's settings pinned."""

import pytest
import torch

from forcediff.model.schedulers import DDIMScheduler, DDPMScheduler, make_betas, make_scheduler

diffusers = pytest.importorskip("diffusers")

PINNED = dict(beta_schedule="squaredcos_cap_v2", beta_start=1e-4, beta_end=0.02, clip_sample=True,
              clip_sample_range=1.0, timestep_spacing="leading", steps_offset=0, thresholding=False)


def oracle_ddpm(prediction_type="epsilon", n=100):
    return diffusers.DDPMScheduler(num_train_timesteps=n, variance_type="fixed_small",
                                   prediction_type=prediction_type, **PINNED)


def oracle_ddim(prediction_type="epsilon", n=100):
    return diffusers.DDIMScheduler(num_train_timesteps=n, set_alpha_to_one=True,
                                   prediction_type=prediction_type, **PINNED)


def test_alphas_cumprod_match_diffusers():
    ours = DDPMScheduler(num_train_timesteps=100)
    torch.testing.assert_close(ours.alphas_cumprod, oracle_ddpm().alphas_cumprod, rtol=0, atol=1e-7)
    linear_ref = diffusers.DDPMScheduler(num_train_timesteps=50, beta_schedule="linear")
    torch.testing.assert_close(make_betas(50, "linear"), linear_ref.betas, rtol=0, atol=1e-9)
    # squaredcos_cap_v2 starts near zero noise and ends near pure noise
    assert ours.alphas_cumprod[0] > 0.999 and ours.alphas_cumprod[-1] < 1e-3


def test_add_noise_matches_diffusers():
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(6, 16, 8, generator=g), torch.randn(6, 16, 8, generator=g)
    t = torch.tensor([0, 1, 17, 50, 98, 99])
    ours = DDPMScheduler().add_noise(x0, eps, t)
    torch.testing.assert_close(ours, oracle_ddpm().add_noise(x0, eps, t), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_ddpm_step_posterior_mean_and_variance_match_diffusers(prediction_type):
    ours, ref = DDPMScheduler(prediction_type=prediction_type), oracle_ddpm(prediction_type)
    ours.set_timesteps(100)
    ref.set_timesteps(100)
    torch.testing.assert_close(ours.timesteps, ref.timesteps)
    g = torch.Generator().manual_seed(1)
    x, out = 1.5 * torch.randn(4, 16, 8, generator=g), torch.randn(4, 16, 8, generator=g)
    for t in [99, 60, 10, 1, 0]:
        mean, var, _ = ours.posterior(out, t, x)
        # the oracle's step with a fixed noise generator: mean is the noiseless part
        ref_mean = ref.step(out, t, x, generator=torch.Generator().manual_seed(7)).prev_sample
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(7))
        if t > 0:
            torch.testing.assert_close(float(var), float(ref._get_variance(t)), rtol=1e-5, atol=1e-9)
            ref_mean = ref_mean - var ** 0.5 * noise
        torch.testing.assert_close(mean, ref_mean, rtol=1e-5, atol=2e-5)
        step = ours.step(out, t, x, generator=torch.Generator().manual_seed(7)).prev_sample
        ref_step = ref.step(out, t, x, generator=torch.Generator().manual_seed(7)).prev_sample
        torch.testing.assert_close(step, ref_step, rtol=1e-5, atol=2e-5)


def test_ddpm_full_trajectory_with_fixed_generator_matches_diffusers():
    ours, ref = DDPMScheduler(), oracle_ddpm()
    ours.set_timesteps(100)
    ref.set_timesteps(100)
    x_o = x_r = torch.randn(2, 16, 8, generator=torch.Generator().manual_seed(3))
    g_o, g_r = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    for t in ours.timesteps.tolist():
        x_o = ours.step(torch.tanh(x_o), t, x_o, generator=g_o).prev_sample
        x_r = ref.step(torch.tanh(x_r), t, x_r, generator=g_r).prev_sample
    torch.testing.assert_close(x_o, x_r, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("steps", [10, 16, 100])
def test_ddim_whole_trajectory_matches_diffusers(prediction_type, steps):
    ours, ref = DDIMScheduler(prediction_type=prediction_type), oracle_ddim(prediction_type)
    ours.set_timesteps(steps)
    ref.set_timesteps(steps)
    assert ours.timesteps.tolist() == ref.timesteps.tolist()
    w = torch.randn(8, 8, generator=torch.Generator().manual_seed(2)) * 0.3
    def model(x, t):                                   # a fixed "network"
        return torch.tanh(x @ w) * (1 + t / 100)

    x_o = x_r = torch.randn(3, 16, 8, generator=torch.Generator().manual_seed(4))
    for t in ours.timesteps.tolist():
        x_o = ours.step(model(x_o, t), t, x_o).prev_sample
        x_r = ref.step(model(x_r, t), t, x_r).prev_sample
    # 100 chained steps amplify float32 rounding of the two libraries' op orders: 1.3e-5 measured
    # on an AVX2 CPU, while one wrong coefficient moves the result by > 1e-2
    torch.testing.assert_close(x_o, x_r, rtol=1e-5, atol=5e-5)


def test_ddim_timesteps_for_ten_steps_are_leading_spaced():
    s = make_scheduler("DDIM")
    s.set_timesteps(10)
    assert s.timesteps.tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    with pytest.raises(ValueError, match="num_inference_steps"):
        s.set_timesteps(101)
    with pytest.raises(ValueError, match="scheduler kind"):
        make_scheduler("euler")
