"""Scoring a trainer's holdout episodes and keeping the best weights (:class:`HoldoutMixin`).

Every ``eval_every`` updates :class:`~torchrl_pcm.training.WorldModelTrainer` scores its holdout
episodes with ``TrainingConfig.selection_metric`` (the one-step dynamics MSE, or a replay error
of :mod:`~torchrl_pcm.training.validation`), copies each improved member's weights into
``best_state``, counts the checks without gain for early stopping, and at the end keeps the
``num_elites`` best members. The mixin holds no state of its own: the trainer's ``model``,
``config``, ``dist``, holdout set and best scores are what it reads and updates.
"""

from __future__ import annotations

import copy
import math
import time

import torch
from tensordict import TensorDictBase

from torchrl_pcm.keys import MASK
from torchrl_pcm.training.validation import replay_errors

__all__ = ["HoldoutMixin", "fold_start_embedding"]


@torch.no_grad()
def fold_start_embedding(model) -> None:
    """Fold a PCM's dynamics weights on z into their bias at the encoder's start embedding: the
    model then predicts as an encoder warm-up trained it, whatever z the encoder gives."""
    model.dynamics.absorb_condition(model.initial_state([model.ensemble_size]).get("embedding"))


class HoldoutMixin:
    """Holdout scoring, best weights and elites of :class:`~torchrl_pcm.training.WorldModelTrainer`."""

    @torch.no_grad()
    def holdout_error(self, batch_size: int = 64) -> float:
        """Masked dynamics MSE on the holdout episodes (normalised units), dropout off; for an
        ensemble, the mean over members (:meth:`member_holdout_errors` has each)."""
        return float(self.member_holdout_errors(batch_size).mean())

    @torch.no_grad()
    def member_holdout_errors(self, batch_size: int = 64) -> torch.Tensor:
        """Each member's masked holdout dynamics MSE, float64 ``[K]`` (every member sees every
        holdout episode). Across processes the batches are split over the ranks and the sums
        all-reduced (every rank must call it)."""
        was_training = self.model.training
        self.model.eval()
        K = self.model.ensemble_size
        err, count = torch.zeros(K, dtype=torch.float64), 0.0
        starts = range(0, len(self._holdout_lengths), batch_size)
        if self.dist is not None:
            starts = starts[self.dist.rank::self.dist.world_size]
        for i in starts:
            batch = self._holdout_batch(i, batch_size)
            out = self._holdout_loss(batch if K == 1 else batch.expand(K, *batch.shape))
            n = float(batch.get(MASK).sum())
            err += out["member_dynamics_mse"].double().cpu() * n
            count += n
        self.model.train(was_training)
        if self.dist is not None:
            total = self.dist.all_reduce(torch.cat([err, torch.tensor([count], dtype=torch.float64)]))
            err, count = total[:-1], float(total[-1])
        return err / max(count, 1.0)

    def _holdout_batch(self, start: int, size: int) -> TensorDictBase:
        """Holdout episodes ``start:start + size``, padded to the longest holdout episode."""
        if self.holdout_data is not None:
            return self.holdout_data[start:start + size]
        stop = min(start + size, len(self._holdout_lengths))
        batch = self.holdout_set.episodes(torch.arange(start, stop), length=int(self._holdout_lengths.max()))
        return batch.to(self.device)

    def _holdout_episodes(self) -> TensorDictBase:
        """Every holdout episode, padded (a memory-mapped dataset's are gathered for the call)."""
        if self.holdout_data is not None:
            return self.holdout_data
        return self.holdout_set.episodes().to(self.device)

    def _evaluate(self) -> bool:
        """Score the holdout; keep each member's best weights; True when patience is exhausted."""
        t = time.perf_counter()
        mse = self.member_holdout_errors()
        metric = self.config.selection_metric
        warming = self.in_warmup
        scored = self.model
        if metric != "dynamics_mse" and warming:  # replayed as they predict once folded, as the MSE scores them
            scored = copy.deepcopy(self.model)
            fold_start_embedding(scored)
        scores = mse if metric == "dynamics_mse" else replay_errors(scored, self._holdout_episodes())[metric]
        score = float(scores.mean())
        self.time_in_eval += time.perf_counter() - t
        if not math.isfinite(score):
            raise FloatingPointError(
                f"training diverged by update {self.updates}: the holdout error is {score}; "
                "nothing non-finite was saved; lower the learning rate"
            )
        # CPU-seconds of this process since fit() began: what the training benchmarks compare
        entry = {"updates": self.updates, "holdout_mse": float(mse.mean()),
                 "cpu_s": time.process_time() - self._cpu_start}
        if metric != "dynamics_mse":
            entry[f"holdout_{metric}"] = score
        if len(scores) > 1:
            entry[f"member_holdout_{'mse' if metric == 'dynamics_mse' else metric}"] = scores.tolist()
        self.history.append(entry)
        self._log({f"holdout/{metric}": score} if metric == "dynamics_mse"
                  else {"holdout/dynamics_mse": entry["holdout_mse"], f"holdout/{metric}": score})
        if warming:  # scored on the start embedding: what the weights predict once folded
            entry["warmup"] = True
        improved = scores < self.member_scores
        if bool(improved.any()):
            self._keep_best(improved)
            self.member_scores = torch.where(improved, scores, self.member_scores)
            self.best_score = float(self.member_scores.mean())
            self.bad_evals = 0
            if self.out_dir is not None and self._is_main() and not warming:  # a warm-up's is written folded
                self.model.save(self.out_dir / "best.pt", state_dict=self.best_state)
        else:
            self.bad_evals += 1
        if warming and self.bad_evals >= self.config.patience:
            self.warmup_end = self.updates  # the dynamics alone stopped improving: the whole model trains next
            return False
        return self.bad_evals >= self.config.patience

    def _keep_best(self, improved: torch.Tensor) -> None:
        """Copy the current weights of the improved members into :attr:`best_state`."""
        current = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        if self.best_state is None or bool(improved.all()):
            self.best_state = current
            return
        rows = improved.nonzero().squeeze(1)
        for name in self.model.member_parameter_names():
            self.best_state[name][rows] = current[name][rows.to(current[name].device)]

    def _keep_elites(self) -> None:
        """Replace the model by its ``num_elites`` best members (by best holdout error)."""
        m = self.config.num_elites
        if m is None or m >= self.model.ensemble_size:
            return
        elites = sorted(torch.argsort(self.member_scores)[:m].tolist())
        self.model = self.model.select_members(elites)
        self.elites = elites
