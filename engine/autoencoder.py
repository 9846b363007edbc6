"""Variant I's compression: a symmetric autoencoder 21 -> 16 -> 5 -> 16 -> 21 (A.4, Tables A.3,
A.4), trained by torch (``search: cma``, torch's bits) or by its compiled copy (``search: lean``).
The only engine module that imports torch: a run of another variant never imports it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from torch import nn

from engine.config import N_JOINTS, PAIR_DIM, STATE_DIM, ExperimentConfig
from engine.encoders import CandidateEncoder, Standardizer, kernel_encoder
from engine.kernels import autoencoder_candidates, autoencoder_candidates_torch, train_autoencoder


class AutoencoderNet(nn.Module):
    """21 -> 16 -> 5 -> 16 -> 21 with PReLU (A.4). The code and the output are linear: the thesis
    names no output activation, and a bounded one could not reproduce unbounded pairs."""

    def __init__(self, hidden: int, latent: int) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(PAIR_DIM, hidden), nn.PReLU(), nn.Linear(hidden, latent))
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.PReLU(), nn.Linear(hidden, PAIR_DIM))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))


_MEAN = 1  # torch's reduction enum for "mean" (torch.nn._reduction.get_enum("mean"))


class FusedAdam:
    """Adam (Kingma & Ba) for the net's parameters: the settings, the state and the step of
    ``torch.optim.Adam(fused=True)``, its fused kernel applied to given gradients, without
    torch.optim itself, whose construction and ``state_dict`` import torch._dynamo (most of a
    run's start-up). The naive reference keeps torch's optimiser (reference/compression.py), and
    tests/test_encoders.py checks the two state for state. ``state_dict`` has torch's layout,
    and ``load_state_dict`` takes torch's too (checkpoints of runs stored before). All
    parameters share one step count, as in torch's optimiser, whose steps are equal while all
    parameters get a gradient at every step."""

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float], eps: float) -> None:
        self.params, self.lr, self.betas, self.eps = params, lr, betas, eps
        self.step_count = torch.zeros((), dtype=torch.float32)
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]

    def step(self, grads: list[torch.Tensor]) -> None:
        """One Adam step with ``grads``, in the order of the parameters."""
        self.step_count.add_(1)
        torch._fused_adam_(
            self.params,
            grads,
            self.exp_avgs,
            self.exp_avg_sqs,
            [],
            [self.step_count] * len(self.params),
            amsgrad=False,
            lr=self.lr,
            beta1=self.betas[0],
            beta2=self.betas[1],
            weight_decay=0.0,
            eps=self.eps,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam's layout: per parameter index its step and moments, and the group."""
        state = {
            i: {"step": self.step_count.clone(), "exp_avg": m, "exp_avg_sq": v}
            for i, (m, v) in enumerate(zip(self.exp_avgs, self.exp_avg_sqs, strict=True))
        }
        group = {"lr": self.lr, "betas": self.betas, "eps": self.eps, "params": list(range(len(self.params)))}
        return {"state": state if int(self.step_count) else {}, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Loads this class's or torch.optim.Adam's ``state_dict`` (no state: before any step)."""
        states = state_dict["state"]
        steps = {float(st["step"]) for st in states.values()}
        if len(steps) > 1:
            raise ValueError("the parameters' Adam step counts differ")
        self.step_count.fill_(steps.pop() if steps else 0.0)
        for i, (m, v) in enumerate(zip(self.exp_avgs, self.exp_avg_sqs, strict=True)):
            m.copy_(states[i]["exp_avg"]) if states else m.zero_()
            v.copy_(states[i]["exp_avg_sq"]) if states else v.zero_()


class AutoencoderEncoder:
    """The autoencoder with its Adam optimiser, trained on all pairs at each episode end."""

    def __init__(self, config: ExperimentConfig, seed: int) -> None:
        self.config = config
        self.standardizer = Standardizer(config.standardize)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = AutoencoderNet(config.ae_hidden, config.latent_dim)
        self.optimizer = FusedAdam(
            list(self.net.parameters()), config.ae_learning_rate, (config.ae_beta1, config.ae_beta2), config.ae_eps
        )
        self.trained = False
        self._compiled_checked: bool | None = None  # compiled_matches_torch for the current weights

    def train(self, pairs: np.ndarray, seed: int, torch_exact: bool = True) -> tuple[list[float], float]:
        """``ae_epochs`` epochs of minibatch Adam on MSE (Eq. 5.3); mean loss per epoch, seconds.
        ``torch_exact``: torch's kernels, autograd's weights bit for bit (``search: cma``, which
        must choose the naive reference's actions). Without (``search: lean``): the compiled
        training (engine.kernels.train_autoencoder), the same minibatches and Adam steps, its
        weights torch's to float32 rounding, without torch's per-kernel calls."""
        start = time.perf_counter()
        self.standardizer.fit(pairs)
        x = torch.from_numpy(self.standardizer(pairs).astype(np.float32))
        generator = torch.Generator().manual_seed(seed)
        orders = (torch.randperm(len(x), generator=generator) for _ in range(self.config.ae_epochs))
        self.net.train()
        losses = self._train_torch(x, orders) if torch_exact else self._train_compiled(x, orders)
        self.net.eval()
        self.trained = True
        self._compiled_checked = None
        return losses, time.perf_counter() - start

    def _train_torch(self, x: torch.Tensor, orders: Iterator[torch.Tensor]) -> list[float]:
        batch, losses = self.config.ae_batch_size, []
        with self._minibatch_steps() as minibatch_step:
            for order in orders:
                shuffled = x[order]  # one gather per epoch
                total = 0.0
                for i in range(0, len(x), batch):
                    xb = shuffled[i : i + batch]
                    total += minibatch_step(xb).item() * len(xb)
                losses.append(total / len(x))
        return losses

    def _train_compiled(self, x: torch.Tensor, orders: Iterator[torch.Tensor]) -> list[float]:
        """engine.kernels.train_autoencoder on the net's parameters and the optimiser's state,
        in place (so ``state_dict`` checkpoints it as the torch training's)."""
        adam = self.optimizer

        def arrays(tensors: list[torch.Tensor]) -> tuple[np.ndarray, ...]:
            return tuple(t.detach().numpy() for t in tensors)  # views: the kernel writes the tensors

        losses, steps = train_autoencoder(
            x.numpy(),
            torch.stack(list(orders)).numpy(),
            self.config.ae_batch_size,
            arrays(adam.params),
            arrays(adam.exp_avgs),
            arrays(adam.exp_avg_sqs),
            int(adam.step_count),
            adam.lr,
            *adam.betas,
            adam.eps,
        )
        adam.step_count.fill_(steps)
        return losses.tolist()

    @contextmanager
    def _minibatch_steps(self) -> Iterator[Callable[[torch.Tensor], torch.Tensor]]:
        """Yields the step xb -> loss: one Adam step on MSE(net(xb), xb).

        It is the textbook step (``zero_grad``; ``loss_fn(net(xb), xb).backward()``;
        ``optimizer.step()``: reference/compression.py's ``Autoencoder.train``) written out as the
        kernels that step runs, bit for bit (tests/test_encoders.py), without the autograd graph
        and ``Adam.step``'s per-call Python, which were half of a minibatch's cost. Forward:
        ``nn.Linear`` on a 2-D input is ``addmm(b, h, W^T)``, ``nn.PReLU`` is ``_prelu_kernel``,
        ``nn.MSELoss`` is ``mse_loss``. Backward (ATen's derivatives.yaml, W^T column-major, h
        row-major): dW = g^T h, db = g summed to b's shape, dh = g W; PReLU's backward kernel,
        the slope's gradient summed to its shape; MSE's ``mse_loss_backward`` of 1."""
        modules = [*self.net.encoder, *self.net.decoder]
        if any(not (isinstance(m, nn.PReLU) or isinstance(m, nn.Linear) and m.bias is not None) for m in modules):
            raise TypeError("the hand-written backward covers nn.Linear with a bias and nn.PReLU")
        # (weight, its transpose, bias) of a Linear, (slope, None, None) of a PReLU
        layers = [
            (m.weight, m.weight.t(), m.bias) if isinstance(m, nn.Linear) else (m.weight, None, None) for m in modules
        ]
        adam = self.optimizer
        mse, mse_backward, prelu_backward = (
            torch._C._nn.mse_loss,
            torch.ops.aten.mse_loss_backward,
            torch.ops.aten._prelu_kernel_backward,
        )
        d_loss = torch.ones((), dtype=layers[0][0].dtype)  # backward()'s seed, ones_like(loss)

        def step(xb: torch.Tensor) -> torch.Tensor:
            inputs, h = [], xb
            for weight, weight_t, bias in layers:
                inputs.append(h)
                h = torch._prelu_kernel(h, weight) if bias is None else torch.addmm(bias, h, weight_t)
            loss = mse(h, xb, _MEAN)
            grad = mse_backward(d_loss, h, xb, _MEAN)
            grads = {}
            for (weight, _, bias), h in zip(reversed(layers), reversed(inputs), strict=False):
                if bias is None:
                    grad, slope = prelu_backward(grad, h, weight)
                    grads[weight] = slope.sum_to_size(weight.shape)
                else:
                    grads[weight] = grad.t().mm(h)
                    grads[bias] = grad.sum_to_size(bias.shape)
                    if h is not xb:  # the input needs no gradient
                        grad = grad.mm(weight)
            adam.step([grads[p] for p in adam.params])
            return loss

        with torch.no_grad():
            yield step

    @torch.inference_mode()
    def encode(self, pairs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(self.standardizer(pairs).astype(np.float32))
        return self.net.encoder(x).numpy().astype(np.float64)

    def candidate_encoder(self, state: np.ndarray, torch_codes: bool = True) -> CandidateEncoder:
        """Codes of (``state``, a) for the actions a of one search (it runs 50 times per decision
        step): the float32 forward pass, compiled (engine.kernels.autoencoder_candidates).
        ``torch_codes``: they must be ``encode``'s bit for bit (``search: cma``, which must choose
        the naive reference's actions); the compiled pass is that only where it is torch's
        arithmetic with these weights on the machine it runs on (``compiled_matches_torch``), elsewhere
        they go through torch's kernels. Without (``search: lean``) the compiled pass serves on
        any machine: its codes are then torch's to float32 rounding (as PCA's candidate codes
        are ``encode``'s to float64 rounding)."""
        s_dim = state.size
        state_row = self._standardize_columns(state, slice(0, s_dim)).astype(np.float32)
        args, latent = self._kernel_args(state_row), self.config.latent_dim
        if not torch_codes or self.compiled_matches_torch():
            return kernel_encoder(autoencoder_candidates, args, latent)
        return kernel_encoder(autoencoder_candidates_torch, args, latent, compiled=False)

    def _kernel_args(self, state_row: np.ndarray) -> tuple:
        """The encoder's arrays as engine.kernels.autoencoder_candidates takes them (views of
        the weights, so valid until the next training)."""
        linear_in, prelu, linear_out = self.net.encoder
        st, s_dim = self.standardizer, state_row.size
        return (
            state_row,
            st.mean[s_dim:],
            st.scale[s_dim:],
            st.enabled,
            *(
                t.detach().numpy()
                for t in (linear_in.weight, linear_in.bias, prelu.weight, linear_out.weight, linear_out.bias)
            ),
        )

    def compiled_matches_torch(self) -> bool:
        """Whether the compiled encoder gives torch's codes bit for bit with the current weights:
        it does where MKL's sgemm sums each output as one FMA chain in order. Its kernels for
        other instruction sets may not: some sum the 16 -> 5 layer in lanes of separate
        multiplies and adds, and the 21 -> 16 layer of 2-3 rows in yet another order
        (benchmarks/results/history.md names the machines).
        Checked on random rows (any other summation order differs on most of them) once per
        training."""
        if self._compiled_checked is None:
            rng = np.random.default_rng(0)
            matches = True
            for rows in (1, 2, 5, self.config.cma_popsize):  # about as large as pairs (rad, rad/s)
                args = self._kernel_args(rng.normal(0.0, 2.0, STATE_DIM).astype(np.float32))
                actions = rng.normal(0.0, 0.2, (rows, N_JOINTS))
                codes = [
                    kernel_encoder(kernel, args, self.config.latent_dim)(actions)
                    for kernel in (autoencoder_candidates, autoencoder_candidates_torch)
                ]
                matches &= np.array_equal(*codes)
            self._compiled_checked = bool(matches)
        return self._compiled_checked

    def _standardize_columns(self, values: np.ndarray, columns: slice) -> np.ndarray:
        """The standardiser on some of a pair's columns (the identity when it is off)."""
        st = self.standardizer
        return (values - st.mean[columns]) / st.scale[columns] if st.enabled else values

    @torch.inference_mode()
    def reconstruct(self, pairs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(self.standardizer(pairs).astype(np.float32))
        y = self.net(x).numpy().astype(np.float64)
        return y * self.standardizer.scale + self.standardizer.mean if self.config.standardize else y

    def state_dict(self) -> dict[str, Any]:
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "trained": self.trained,
            "standardizer": (self.standardizer.mean, self.standardizer.scale),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.trained = state["trained"]
        self.standardizer.mean, self.standardizer.scale = state["standardizer"]
        self.net.eval()
        self._compiled_checked = None
