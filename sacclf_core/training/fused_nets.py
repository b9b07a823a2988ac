"""SB3's MLP actor and twin critics with their backward passes written out, for the fused update.

:class:`FlatParameters` moves a network's parameters into one contiguous tensor (the modules keep
their ``nn.Parameter`` objects, whose data become views of it) with a gradient tensor alike, so
that the twin critics' stacked weights, the actor's two heads, the Polyak update and the
gradients are views and single operations. :class:`StackedMLP` is a ``nn.Sequential`` of
``nn.Linear`` layers and ReLU/Tanh/Identity activations, for one network (2-D products) or
several of one shape (batched products); its :meth:`~StackedMLP.backward` is the chain rule in
matrix products under ``no_grad``, with the activations' backward kernels autograd would run, and
gives the parameters' gradients, the input's, or both. Used by
:mod:`sacclf_core.training.fast_update`; the maths: docs/design-notes.md#sacclf_core.training.fast_update.
"""

from __future__ import annotations

import itertools
from typing import Any

import torch as th
from torch import nn

_aten = th.ops.aten


def _relu_backward(grad: th.Tensor, out: th.Tensor, dest: th.Tensor) -> th.Tensor:
    # what autograd runs for relu (from its output)
    return _aten.threshold_backward.grad_input(grad, out, 0, grad_input=dest)


def _tanh_backward(grad: th.Tensor, out: th.Tensor, dest: th.Tensor) -> th.Tensor:
    return _aten.tanh_backward.grad_input(grad, out, grad_input=dest)


#: activation -> (forward in place, backward from the upstream gradient and the activation's
#: output into a given tensor)
ACTIVATIONS: dict[type, tuple[Any, Any]] = {
    nn.ReLU: (th.relu_, _relu_backward),
    nn.Tanh: (th.tanh_, _tanh_backward),
    nn.Identity: (None, None),
}


class UnsupportedModelError(ValueError):
    """The model has a part the fused update does not reproduce (the message names it)."""


class FlatParameters:
    """``groups`` of parameters held in one contiguous tensor :attr:`data`, in order, each
    parameter's ``.data`` a view of it (the ``nn.Parameter`` objects, so modules, optimisers and
    state dicts keep theirs); :attr:`grad` is a tensor alike whose views are the gradients
    (:meth:`attach_grads`). :meth:`group` is a group's parameters as one tensor: those of the
    same shape stacked, or rows of one width joined (``view(-1, *shape[1:])``)."""

    def __init__(self, groups: list[list[th.Tensor]], *, grads: bool = True) -> None:
        params = [p for g in groups for p in g]
        if len({id(p) for p in params}) != len(params):
            raise UnsupportedModelError("a parameter appears twice in one network")
        first = params[0]
        self.data = th.empty(sum(p.numel() for p in params), dtype=first.dtype, device=first.device)
        self.grad = th.zeros_like(self.data) if grads else None
        self.params = params
        self.spans: list[tuple[int, int, tuple[int, ...]]] = []
        self.grads: list[th.Tensor] = []
        start = 0
        for g in groups:
            begin = start
            for p in g:
                view = self.data[start:start + p.numel()].view_as(p)
                view.copy_(p.detach())
                p.data = view
                if self.grad is not None:
                    self.grads.append(self.grad[start:start + p.numel()].view_as(p))
                start += p.numel()
            self.spans.append((begin, start, tuple(g[0].shape)))
        self.ptrs = [p.data_ptr() for p in params]

    def group(self, i: int, of: th.Tensor | None = None) -> th.Tensor:
        """Group ``i`` of :attr:`data` (or of ``of``, e.g. :attr:`grad`) as one tensor."""
        begin, end, shape = self.spans[i]
        return (self.data if of is None else of)[begin:end].view(-1, *shape[1:])

    def views(self, of: th.Tensor) -> list[th.Tensor]:
        """``of`` (a tensor like :attr:`data`) as views shaped as the parameters, in order."""
        out, start = [], 0
        for p in self.params:
            out.append(of[start:start + p.numel()].view_as(p))
            start += p.numel()
        return out

    def intact(self) -> bool:
        """Whether the parameters' data are still the views (not replaced, e.g. by ``.to``, which
        replaces them all: the first and the last are checked)."""
        return self.params[0].data_ptr() == self.ptrs[0] and self.params[-1].data_ptr() == self.ptrs[-1]

    def attach_grads(self) -> None:
        """Each parameter's ``.grad`` its view of :attr:`grad` (SB3's ``zero_grad`` drops them)."""
        if self.params[0].grad is not self.grads[0] or self.params[-1].grad is not self.grads[-1]:
            for p, g in zip(self.params, self.grads, strict=True):
                p.grad = g


def _layers(seq: Any, where: str) -> list[tuple[nn.Linear, Any]]:
    """``seq``'s (Linear, the activation after it or None) pairs, or UnsupportedModelError."""
    out: list[tuple[nn.Linear, Any]] = []
    for i, mod in enumerate(seq):
        if isinstance(mod, nn.Linear):
            if mod.bias is None:
                raise UnsupportedModelError(f"{where}'s layer {i} is a Linear without bias")
            out.append((mod, None))
        elif type(mod) in ACTIVATIONS and out and out[-1][1] is None:
            out[-1] = (out[-1][0], type(mod))
        else:
            allowed = ", ".join(t.__name__ for t in ACTIVATIONS)
            raise UnsupportedModelError(f"{where}'s layer {i} is a {type(mod).__name__}, which the fused update "
                                        f"does not differentiate (Linear layers, each followed by at most one "
                                        f"{allowed})")
    if not out:
        raise UnsupportedModelError(f"{where} has no Linear layer")
    return out


class StackedMLP:
    """``nets`` (``nn.Sequential`` MLPs of one shape) evaluated as one: on (B, in) inputs, output
    (B, out) for one network, (n, B, out) for n, each layer one ``addmm`` or ``baddbmm``.

    ``heads``: Linear layers on the last hidden layer, joined into one (a SAC actor's mean and
    log standard deviation; one network only). The parameters are moved into :attr:`flat`,
    layer by layer: the weights, then the biases, each stacked over the networks (so two
    instances on networks of one shape lay them out alike); ``grads``: with gradient buffers."""

    @staticmethod
    def check(net: Any, where: str) -> None:
        """Raise UnsupportedModelError, naming the layer, if ``net`` is not such an MLP."""
        _layers(net, where)

    def __init__(self, nets: list[Any], where: str, heads: tuple[nn.Linear, ...] = (), grads: bool = True) -> None:
        per_net = [_layers(net, where) for net in nets]
        shapes = [[(lin.weight.shape, act) for lin, act in layers] for layers in per_net]
        if any(s != shapes[0] for s in shapes):
            raise UnsupportedModelError(f"{where}'s networks differ in their layers")
        layers = per_net[0]
        if heads:
            if len(nets) != 1 or layers[-1][1] is None or any(h.bias is None for h in heads):
                raise UnsupportedModelError(f"{where}'s heads must follow an activation, with biases")
            layers = [*layers, (heads, None)]
            per_net = [[*per_net[0], (heads, None)]]
        groups: list[list[th.Tensor]] = []
        for i in range(len(layers)):
            mods = [m for net in per_net for m in (net[i][0] if isinstance(net[i][0], tuple) else (net[i][0],))]
            groups += [[m.weight for m in mods], [m.bias for m in mods]]
        self.n = len(nets)
        #: the heads' output widths: evaluated one by one, as their own Linear layers are (a joined
        #: product can round otherwise: a product with one output column takes another kernel)
        self.head_sizes = [h.out_features for h in heads]
        self.flat = FlatParameters(groups, grads=grads)
        self.acts = [ACTIVATIONS[act] if act is not None else (None, None) for _, act in layers]
        self._buffers: dict[tuple[Any, ...], th.Tensor] = {}
        self._views: dict[Any, tuple[th.Tensor, th.Tensor]] = {}
        grad = self.flat.grad
        self.weights = [self._shaped(2 * i, None) for i in range(len(layers))]
        self.biases = [self._shaped(2 * i + 1, None) for i in range(len(layers))]
        self.weight_grads = [self._shaped(2 * i, grad) for i in range(len(layers))] if grads else []
        self.bias_grads = [self._shaped(2 * i + 1, grad) for i in range(len(layers))] if grads else []
        self.weights_t = [w.transpose(-2, -1) for w in self.weights]  # the forward pass's operands
        starts = [sum(self.head_sizes[:k]) for k in range(len(self.head_sizes) + 1)]
        self.heads = [(self.biases[-1][:, a:b], self.weights_t[-1][:, a:b]) for a, b in itertools.pairwise(starts)]

    def _shaped(self, group: int, of: th.Tensor | None) -> th.Tensor:
        """A layer's weights (n, out, in) or biases (n, 1, out), for one network (out, in), (1, out)."""
        t = self.flat.group(group, of)
        if self.n == 1:
            return t.view(1, -1) if t.dim() == 1 else t
        return t.view(self.n, -1, *t.shape[1:]) if t.dim() > 1 else t.view(self.n, 1, -1)

    def buffer(self, key: tuple[Any, ...], shape: Any, dtype: th.dtype | None = None) -> th.Tensor:
        """A tensor kept for ``key`` (which determines its ``shape`` and ``dtype``, by default the
        parameters'), reused from step to step (fresh large tensors cost page faults: the
        allocator returns them to the system)."""
        buf = self._buffers.get(key)
        if buf is None:
            flat = self.flat.data
            buf = self._buffers[key] = th.empty(shape, dtype=dtype or flat.dtype, device=flat.device)
        return buf

    def _view(self, key: Any, base: th.Tensor, make: Any) -> th.Tensor:
        """``make(base)``, a view, kept while ``base`` is the same tensor (a buffer: each step's)."""
        kept = self._views.get(key)
        if kept is None or kept[0] is not base:
            kept = self._views[key] = (base, make(base))
        return kept[1]

    def forward(self, x: th.Tensor) -> list[th.Tensor]:
        """The input and every layer's output, after its activation (the last is the output; with
        heads, the last entries are the heads' outputs, one each). The outputs are this network's
        buffers, overwritten by its next pass on as many rows (so is an input in :meth:`buffer`)."""
        n, hs = self.n, [x]
        h = self._view("x", x, lambda t: t.expand(n, *t.shape)) if n > 1 else x
        lead = (n,) if n > 1 else ()
        last, rows = len(self.weights) - 1, x.shape[0]
        for i, (w, b, (act, _)) in enumerate(zip(self.weights_t, self.biases, self.acts, strict=True)):
            if i == last and self.heads:
                for k, (head_b, head_w) in enumerate(self.heads):
                    hs.append(th.addmm(head_b, h, head_w, out=self.buffer(("head", k, rows), (rows, head_w.shape[1]))))
                return hs
            out = self.buffer(("h", i, rows), (*lead, rows, w.shape[-1]))
            h = th.baddbmm(b, h, w, out=out) if n > 1 else th.addmm(b, h, w, out=out)
            if act is not None:
                act(h)
            hs.append(h)
        return hs

    def backward(self, grad: th.Tensor, hs: list[th.Tensor], *, params: bool = True,
                 inputs: slice | None = None, rows: int | None = None) -> th.Tensor | None:
        """Back from ``grad``, the gradient at the output of :meth:`forward`'s ``hs``: the
        parameters' gradients written to :attr:`flat`'s (``params``), and the gradient with
        respect to the input's columns ``inputs`` returned (summed over the networks). ``rows``:
        ``grad`` is for the first ``rows`` rows of the forward pass's batch only."""
        n, size = self.n, grad.shape[-2]
        for i in range(len(self.weights) - 1, -1, -1):
            h_out, h_in = hs[min(i + 1, len(hs) - 1)], hs[i]
            if rows is not None:
                h_out = self._view(("rows out", i, rows), h_out, lambda t: t[..., :rows, :])
                h_in = self._view(("rows in", i, rows), h_in, lambda t: t[:rows])
            backward = self.acts[i][1]
            if backward is not None:
                grad = backward(grad, h_out, self.buffer(("g", i, size), h_out.shape))
            if params:
                grad_t = self._view(("t", i), grad, lambda t: t.transpose(-2, -1))
                if n > 1:
                    x = self._view(("x", i), h_in, lambda t: t.expand(n, *t.shape)) if i == 0 else h_in
                    th.bmm(grad_t, x, out=self.weight_grads[i])
                else:
                    th.mm(grad_t, h_in, out=self.weight_grads[i])
                th.sum(grad, dim=-2, keepdim=True, out=self.bias_grads[i])
            w = self.weights[i]
            if i > 0:
                out = self.buffer(("g", i - 1, size), h_in.shape)
                if w.shape[-2] == 1:  # one output (a Q-value): the product is an outer one
                    grad = th.mul(grad, w, out=out)
                else:
                    grad = th.bmm(grad, w, out=out) if n > 1 else th.mm(grad, w, out=out)
            elif inputs is not None:  # all the columns, then the few: the faster product on CPU
                return th.bmm(grad, w)[..., inputs].sum(0) if n > 1 else th.mm(grad, w)[..., inputs]
        return None


__all__ = ["ACTIVATIONS", "FlatParameters", "StackedMLP", "UnsupportedModelError"]
