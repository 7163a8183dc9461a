import pytest
import torch as th

from sb3_qprop.common.surrogate import Surrogate

th.set_num_threads(1)


@pytest.fixture
def nan_at_second_surrogate_call(monkeypatch):
    """
    :return: a function that, once called, makes the 2nd evaluation of a ``Surrogate`` from then on (the 2nd Adam
        step, or PPO's 2nd minibatch) return a NaN objective, and returns the objectives evaluated since (a list)
    """

    def install() -> list:
        surrogate, calls = Surrogate.__call__, []

        def surrogate_with_nan_at_second_call(self, *args):
            objective, distribution = surrogate(self, *args)
            calls.append(objective)
            return (objective * float("nan") if len(calls) == 2 else objective), distribution

        monkeypatch.setattr(Surrogate, "__call__", surrogate_with_nan_at_second_call)
        return calls

    return install
