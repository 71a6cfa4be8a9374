"""One policy step per 20 Hz tick: the stateful inference engines.

Both engines carry the LSTM state (h, c) across calls, so a tick costs one
LSTM time step whatever the window length, and both expose the same
interface: ``step(z_f) -> z_l_hat`` (physical units, float64 arrays of 6)
and ``reset()``.

- :class:`FusedStep` (CPU): numpy float32 with everything folded in ahead of
  time. Per layer ONE matrix-vector product on the concatenation [x, h]
  against the pre-concatenated gate weights [W_ih | W_hh] (biases summed),
  gates reordered to (i, f, o, g) with the sigmoid rows pre-scaled by 1/2 so
  one ``tanh`` over all four gates does both nonlinearities
  (sigmoid(a) = (tanh(a/2) + 1) / 2). The input normalisation is folded
  into the first layer, the output de-normalisation into the head. Every
  buffer is allocated once; a step allocates nothing but its 6-number result.
- :class:`TorchStep`: the torch module itself, one time step per call, on
  any device (the CUDA path; on CPU it is the reference the fused step is
  checked against and what ``bench lcfa`` compares with).
"""
from __future__ import annotations

import numpy as np
import torch

from .model import LCFANet, Normalization, predict_zl


class FusedStep:
    def __init__(self, net: LCFANet, norm: Normalization):
        arch = net.arch
        hidden, layers = arch.hidden, arch.layers
        self.hidden, self.layers = hidden, layers
        lstm = net.lstm
        # torch's gate order is (i, f, g, o); put the three sigmoid gates first
        order = np.concatenate([np.arange(0, 2 * hidden), np.arange(3 * hidden, 4 * hidden),
                                np.arange(2 * hidden, 3 * hidden)])
        scale = np.concatenate([np.full(3 * hidden, 0.5), np.ones(hidden)])[:, None]
        self.weights, self.biases, self.inputs = [], [], []
        for layer in range(layers):
            w_ih = getattr(lstm, f"weight_ih_l{layer}").detach().double().cpu().numpy()
            w_hh = getattr(lstm, f"weight_hh_l{layer}").detach().double().cpu().numpy()
            bias = (getattr(lstm, f"bias_ih_l{layer}") + getattr(lstm, f"bias_hh_l{layer}")).detach().double().cpu().numpy()
            if layer == 0:
                # W (z - mean) / std = (W / std) z - W (mean / std)
                bias = bias - w_ih @ (norm.in_mean / norm.in_std)
                w_ih = w_ih / norm.in_std[None, :]
            w = np.concatenate([w_ih, w_hh], axis=1)[order] * scale
            self.weights.append(np.ascontiguousarray(w, dtype=np.float32))
            self.biases.append(np.ascontiguousarray(bias[order] * scale[:, 0], dtype=np.float32))
            self.inputs.append(np.zeros(w.shape[1], dtype=np.float32))   # [x, h] of this layer
        w_out = net.head.weight.detach().double().cpu().numpy()
        b_out = net.head.bias.detach().double().cpu().numpy()
        self.w_out = np.ascontiguousarray(norm.out_std[:, None] * w_out, dtype=np.float32)
        self.b_out = (norm.out_std * b_out + norm.out_mean).astype(np.float64)
        self.skip = norm.skip.copy()
        self.cells = [np.zeros(hidden, dtype=np.float32) for _ in range(layers)]
        self.gates = np.zeros(4 * hidden, dtype=np.float32)
        self.tmp = np.zeros(hidden, dtype=np.float32)
        self.y = np.zeros(6, dtype=np.float32)
        g = self.gates
        self._sig = g[:3 * hidden]
        self._i, self._f, self._o, self._g = (g[:hidden], g[hidden:2 * hidden], g[2 * hidden:3 * hidden],
                                              g[3 * hidden:])
        in0 = self.inputs[0].shape[0] - hidden
        # where each layer writes its h: the tail of its own input buffer
        # (its recurrent input next step), copied into the next layer's head
        self._h = [self.inputs[layer][(in0 if layer == 0 else hidden):] for layer in range(layers)]
        self._x0 = self.inputs[0][:in0]

    def reset(self) -> None:
        for buf in self.inputs:
            buf[:] = 0.0
        for c in self.cells:
            c[:] = 0.0

    def step(self, z: np.ndarray) -> np.ndarray:
        gates, sig, tmp = self.gates, self._sig, self.tmp
        i, f, o, g = self._i, self._f, self._o, self._g
        self._x0[:] = z
        last = self.layers - 1
        for layer in range(self.layers):
            np.dot(self.weights[layer], self.inputs[layer], out=gates)
            np.add(gates, self.biases[layer], out=gates)
            np.tanh(gates, out=gates)
            np.multiply(sig, 0.5, out=sig)
            np.add(sig, 0.5, out=sig)
            c = self.cells[layer]
            np.multiply(c, f, out=c)
            np.multiply(i, g, out=tmp)
            np.add(c, tmp, out=c)
            h = self._h[layer]
            np.tanh(c, out=h)
            np.multiply(h, o, out=h)
            if layer < last:
                self.inputs[layer + 1][:self.hidden] = h
        np.dot(self.w_out, self._h[last], out=self.y)
        return self.y + self.b_out + self.skip * z


class TorchStep:
    def __init__(self, net: LCFANet, norm: Normalization, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.norm = norm
        self.state: tuple[torch.Tensor, torch.Tensor] | None = None
        self._x = torch.zeros(1, 1, 6, device=self.device)
        self._mean = torch.as_tensor(norm.in_mean, dtype=torch.float32, device=self.device)
        self._inv_std = torch.as_tensor(1.0 / norm.in_std, dtype=torch.float32, device=self.device)

    def reset(self) -> None:
        self.state = None

    @torch.inference_mode()
    def step(self, z: np.ndarray) -> np.ndarray:
        self._x.view(6).copy_(torch.from_numpy(np.asarray(z, dtype=np.float32)))
        self._x.sub_(self._mean).mul_(self._inv_std)
        out, self.state = self.net(self._x, self.state)
        return predict_zl(out.view(6).double().cpu().numpy(), z, self.norm)


def resolve_device(setting: str) -> str:
    """'auto' -> 'cuda' when a GPU is usable, else 'cpu'; anything else as given."""
    if setting == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if setting.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {setting!r} requested but CUDA is not available")
    return setting


def make_step(net: LCFANet, norm: Normalization, device: str = "auto") -> FusedStep | TorchStep:
    """The engine for a device: fused numpy on CPU, the torch module on CUDA."""
    device = resolve_device(device)
    if device == "cpu":
        return FusedStep(net, norm)
    return TorchStep(net, norm, device)
