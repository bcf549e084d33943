r"""A small ensemble of multilayer perceptrons: trained with torch, evaluated with numpy.

Each member maps inputs x (already standardised) through ``len(hidden)`` tanh layers to
outputs in (0, 1) through a logistic sigmoid,

.. math::

    h_0 = x, \quad h_{l+1} = \tanh(W_l h_l + b_l), \quad y = \sigma(W_L h_L + b_L),

so that the caller can map y linearly (or logarithmically) into a bounded parameter range.
The members differ only by their seed (initial weights and mini-batch order); their spread is
the ensemble's uncertainty (Lakshminarayanan et al., NeurIPS 2017, "deep ensembles").

Training: Adam (Kingma & Ba 2015), mean squared error on y, full reproducibility from the
seed on one CPU thread (``torch.manual_seed``; deterministic algorithms).  The weights are
exported as float64 numpy arrays, so inference needs neither torch nor a GPU (a forward pass of
the ensemble is a few small matrix products: microseconds per eye).
"""

from dataclasses import dataclass

import numpy as np

__all__ = ["MLPEnsemble", "train_ensemble"]


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # overflow-free logistic


@dataclass(frozen=True)
class MLPEnsemble:
    """Weights of the ensemble.

    Attributes
    ----------
    members : tuple of tuple of (ndarray, ndarray)
        Per member, per layer, (W (n_out, n_in), b (n_out,)).
    """

    members: tuple

    @property
    def n_inputs(self):
        return self.members[0][0][0].shape[1]

    @property
    def n_outputs(self):
        return self.members[0][-1][0].shape[0]

    def member_outputs(self, x):
        """y per member, shape (n_members, m, n_outputs), for inputs x (m, n_inputs)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if x.shape[1] != self.n_inputs:
            raise ValueError(f"inputs have {x.shape[1]} columns, the network takes {self.n_inputs}")
        out = []
        for layers in self.members:
            h = x
            for W, b in layers[:-1]:
                h = np.tanh(h @ W.T + b)
            W, b = layers[-1]
            out.append(_sigmoid(h @ W.T + b))
        return np.array(out)

    def to_arrays(self, prefix="net"):
        """Flat dict of arrays (for ``np.savez``)."""
        d = {f"{prefix}_shape": np.array([len(self.members), len(self.members[0])])}
        for i, layers in enumerate(self.members):
            for j, (W, b) in enumerate(layers):
                d[f"{prefix}_{i}_{j}_W"] = W
                d[f"{prefix}_{i}_{j}_b"] = b
        return d

    @classmethod
    def from_arrays(cls, arrays, prefix="net"):
        n_members, n_layers = (int(v) for v in arrays[f"{prefix}_shape"])
        return cls(members=tuple(
            tuple((np.asarray(arrays[f"{prefix}_{i}_{j}_W"], dtype=float),
                   np.asarray(arrays[f"{prefix}_{i}_{j}_b"], dtype=float))
                  for j in range(n_layers)) for i in range(n_members)))


def _torch_member(n_in, hidden, n_out):
    import torch

    layers = []
    for h in hidden:
        layers += [torch.nn.Linear(n_in, h, dtype=torch.float64), torch.nn.Tanh()]
        n_in = h
    layers += [torch.nn.Linear(n_in, n_out, dtype=torch.float64), torch.nn.Sigmoid()]
    return torch.nn.Sequential(*layers)


def train_ensemble(x, y, n_members=5, hidden=(64, 64), epochs=200, batch_size=256,
                   learning_rate=2e-3, weight_decay=0.0, seed=0, x_valid=None, y_valid=None):
    """Train an :class:`MLPEnsemble` on (x, y), y in [0, 1].

    Parameters
    ----------
    x : array_like (m, n_inputs)
        Standardised inputs.
    y : array_like (m, n_outputs)
        Targets in [0, 1].
    n_members : int
    hidden : tuple of int
        Widths of the tanh layers.
    epochs, batch_size, learning_rate, weight_decay
        Adam; the learning rate decays by cosine annealing to 1 % over the epochs.
    seed : int
        Member i uses seed + i.
    x_valid, y_valid : array_like, optional
        A validation set: its MSE per member is returned in the history.

    Returns
    -------
    MLPEnsemble, dict
        The weights and a history (final training / validation MSE per member).
    """
    import torch

    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise ValueError(f"x (m, n_in) and y (m, n_out) with equal m; got {x.shape}, {y.shape}")
    if np.any((y < 0) | (y > 1)):
        raise ValueError("targets y must lie in [0, 1]")
    for name, v in (("n_members", n_members), ("epochs", epochs), ("batch_size", batch_size)):
        if int(v) < 1:
            raise ValueError(f"{name} = {v!r}: must be >= 1")
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    X = torch.as_tensor(x)
    Y = torch.as_tensor(y)
    members, history = [], {"train_mse": [], "valid_mse": []}
    for i in range(int(n_members)):
        torch.manual_seed(int(seed) + i)
        net = _torch_member(x.shape[1], tuple(hidden), y.shape[1])
        opt = torch.optim.Adam(net.parameters(), lr=learning_rate, weight_decay=weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=int(epochs),
                                                           eta_min=0.01 * learning_rate)
        gen = torch.Generator().manual_seed(int(seed) + 1000 + i)
        for _ in range(int(epochs)):
            perm = torch.randperm(X.shape[0], generator=gen)
            for k in range(0, X.shape[0], int(batch_size)):
                idx = perm[k:k + int(batch_size)]
                opt.zero_grad()
                loss = torch.mean((net(X[idx]) - Y[idx]) ** 2)
                loss.backward()
                opt.step()
            sched.step()
        with torch.no_grad():
            history["train_mse"].append(float(torch.mean((net(X) - Y) ** 2)))
            if x_valid is not None:
                pv = net(torch.as_tensor(np.asarray(x_valid, dtype=float)))
                history["valid_mse"].append(
                    float(torch.mean((pv - torch.as_tensor(np.asarray(y_valid, dtype=float))) ** 2)))
        lin = [m for m in net if isinstance(m, torch.nn.Linear)]
        members.append(tuple((m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy())
                             for m in lin))
    return MLPEnsemble(members=tuple(members)), history
