"""The one interface that SAC and PPO use for every policy head.

A *policy head* turns the raw output of a network, shape ``(B, n_params)``,
into an :class:`ActionDistribution` over environment actions of shape
``(B, action_dim)``. The algorithms never look inside: BPP and GPP heads are
interchangeable by config.
"""

from __future__ import annotations

import abc

from torch import Tensor

__all__ = ["ActionDistribution", "PolicyHead", "score_corrected_mean"]


class ActionDistribution(abc.ABC):
    """A batch of action distributions. Every method is batched over dim 0.

    Shapes: actions are ``(B, action_dim)``; ``log_prob`` and ``entropy``
    return ``(B,)`` (joint over all action components).
    """

    @abc.abstractmethod
    def sample(self) -> Tensor:
        """One action per row, without gradient."""

    @abc.abstractmethod
    def rsample(self) -> Tensor:
        """One action per row, differentiable with respect to the parameters."""

    @abc.abstractmethod
    def log_prob(self, action: Tensor) -> Tensor:
        """Joint log-density of ``action`` (``(B, action_dim)``), shape ``(B,)``."""

    @abc.abstractmethod
    def entropy(self) -> Tensor:
        """Joint differential entropy, shape ``(B,)`` (an estimate where no closed form)."""

    @property
    @abc.abstractmethod
    def mode(self) -> Tensor:
        """The most likely action, ``(B, action_dim)``: used for evaluation."""

    def rsample_with_log_prob(self) -> tuple[Tensor, Tensor]:
        """``(action, log_prob(action))`` with gradients; heads may fuse the two."""
        action = self.rsample()
        return action, self.log_prob(action)

    def rsample_with_log_prob_and_score(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(action, log_prob(action), score)``; the score is ``(B,)`` and zero in value.

        Where ``rsample``'s gradient is exact (Gaussians) the score is a
        constant zero. Where it is not (a Bingham head's dispersions, sampled
        by acceptance-rejection), the score's gradient is the correction
        that :func:`score_corrected_mean` turns into an unbiased gradient of
        a per-sample loss.
        """
        action, log_prob = self.rsample_with_log_prob()
        return action, log_prob, log_prob.new_zeros(log_prob.shape)


def score_corrected_mean(loss: Tensor, score: Tensor) -> Tensor:
    """``mean_b loss_b``, with a gradient that is unbiased through ``score``'s samples.

    ``loss`` ``(B,)`` is a per-sample loss of actions drawn with ``score``
    ``(B,)`` (:meth:`ActionDistribution.rsample_with_log_prob_and_score`).
    Returns the surrogate ``mean_b [loss_b + (loss_b - c_b) score_b]`` with
    ``(loss_b - c_b)`` detached, whose value is ``mean(loss)`` (the score is
    zero) and whose gradient is the pathwise one plus the score-function
    correction. The baseline ``c_b`` is the mean of the *other* rows' losses
    (leave-one-out), so it is independent of row ``b``'s sample and the
    correction stays unbiased; it removes the part of the loss common to the
    batch, which only adds variance. A score without gradient (every
    Gaussian head) gives plain ``loss.mean()``.
    """
    if loss.shape != score.shape or loss.dim() != 1:
        raise ValueError(
            f"loss and score must both have shape (B,), got {tuple(loss.shape)} "
            f"and {tuple(score.shape)}"
        )
    if not score.requires_grad:
        return loss.mean()
    n = loss.shape[0]
    centred = loss.detach()
    if n > 1:
        centred = (centred - centred.mean()) * (n / (n - 1))  # loss_b - mean of the others
    return (loss + centred * score).mean()


class PolicyHead(abc.ABC):
    """Maps raw network outputs ``(B, n_params)`` to an :class:`ActionDistribution`."""

    #: Number of raw network outputs the head consumes.
    n_params: int
    #: Size of the environment action vector the head produces.
    action_dim: int

    @abc.abstractmethod
    def distribution(self, params: Tensor) -> ActionDistribution:
        """Build the distribution; raises ``ValueError`` on a wrong last dimension."""

    @abc.abstractmethod
    def default_target_entropy(self) -> float:
        """SAC's default entropy target for this head (documented per head)."""
