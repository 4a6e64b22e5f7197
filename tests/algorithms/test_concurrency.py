"""The second term computed and backpropagated on another thread: the gradients of the two
passes run one after the other, bit for bit, and the same random draws."""

from __future__ import annotations

import threading

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from metadreamer_rl.algorithms.concurrency import backward_concurrently, beside


def _net_and_terms(seed: int = 0):
    """A shared network; the first term, and the second's function of its detached output."""
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(5, 32), nn.ELU(), nn.GRU(32, 32, batch_first=True))
    x, y = torch.randn(6, 7, 5), torch.randn(4, 9, 5)

    def terms():
        out = net(x)[0]
        first = out.square().mean()
        anchor = out.detach()  # what the second term reads of the first: detached

        def second():
            noise = torch.randn(4, 1, 32)  # a random draw, as the imagined-context term makes
            value = (net(y)[0][:, :7] + noise - anchor[:4]).abs().mean()
            return TensorDict({"loss_second": value, "second_error": value.detach()}, [])

        return first, second

    return net, terms


def _grads(net):
    return [p.grad.clone() for p in net.parameters()]


def test_the_gradients_and_draws_are_those_of_the_two_passes_one_after_the_other():
    net, terms = _net_and_terms()
    torch.manual_seed(1)
    first, second = terms()
    first.backward()
    expected_terms = second()
    expected_terms["loss_second"].backward()
    expected = _grads(net)
    for _ in range(5):  # every run the same, bit for bit: two contributions commute
        net.zero_grad(set_to_none=True)
        torch.manual_seed(1)
        got_terms = backward_concurrently(*terms())
        assert torch.equal(got_terms["loss_second"], expected_terms["loss_second"].detach())
        assert not got_terms["loss_second"].requires_grad
        for got, want in zip(_grads(net), expected, strict=True):
            assert torch.equal(got, want)


def test_without_a_second_term_it_is_a_plain_backward():
    net, terms = _net_and_terms()
    terms()[0].backward()
    expected = _grads(net)
    net.zero_grad(set_to_none=True)
    assert backward_concurrently(terms()[0], None) is None
    for got, want in zip(_grads(net), expected, strict=True):
        assert torch.equal(got, want)


def test_the_worker_s_error_is_raised_here():
    _, terms = _net_and_terms()
    first, _ = terms()

    def failing():
        raise ArithmeticError("from the worker")

    with pytest.raises(ArithmeticError, match="from the worker"):
        backward_concurrently(first, failing)


def test_a_second_term_without_losses_is_named():
    _, terms = _net_and_terms()
    first, _ = terms()
    with pytest.raises(ValueError, match=r"no loss_\* entry: \['error'\]"):
        backward_concurrently(first, lambda: TensorDict({"error": torch.zeros(())}, []))


def test_a_non_scalar_loss_is_refused():
    with pytest.raises(ValueError, match=r"scalar loss, got shape \(2,\)"):
        backward_concurrently(torch.ones(2, requires_grad=True), None)


def test_beside_runs_the_work_on_another_thread_while_the_body_runs():
    started, body_done = threading.Event(), threading.Event()

    def work():
        started.set()
        # The work waits on the body: only if the two run at once does it see the event. The
        # timeout only keeps a broken `beside` (work before the body) from hanging the suite.
        return body_done.wait(timeout=600), threading.current_thread().name

    with beside(work) as pending:
        started.wait(timeout=600)
        body_done.set()
    assert pending.done()
    saw_the_body, thread = pending.result()
    assert saw_the_body
    assert thread != threading.current_thread().name


def test_beside_waits_for_the_work_when_the_body_raises_and_passes_on_its_error():
    finished = []

    def work():
        finished.append(True)
        raise ArithmeticError("from the work")

    with pytest.raises(KeyError), beside(work) as pending:
        raise KeyError("from the body")
    assert finished == [True]
    with pytest.raises(ArithmeticError, match="from the work"):
        pending.result()


def test_beside_nothing_yields_none():
    with beside(None) as pending:
        assert pending is None
