"""A yes/no question about a frame and the arm's state, learnt from examples: P(yes | frame, state).

Per-state routing asks one for each pair of neighbouring tiers: *would the cheaper tier's label
differ from the dearer one's here?* (the difference classifier of Zhang & Chaudhuri, *Active
Learning from Weak and Strong Labelers*, NeurIPS 2015). It is the policy's own network shape
(the keypoint network: it already measures where the goal lies from the gripper and what stands
around it), with its first output read as a probability, p = (1 + tanh h) / 2 = sigmoid(2h), and
trained by weighted binary cross-entropy on a LabelledDataset's frames.

Cost-sensitive, as the routing needs it: a missed "yes" (a disagreement sent to the cheaper tier)
costs a wrong label, a false alarm only money. So positives weigh as much in all as negatives,
and `threshold_for_misses` sets the decision threshold on held-out examples so that at most a
given share of the positives fall below it.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.stats import binom

from backend.learning import preprocess
from backend.learning.architecture import KeypointArchitecture
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import KeypointPolicy
from backend.learning.spec import seeded_policy
from backend.learning.training import BatchSampler, frame_measures, predict

BATCH = 64
EPOCHS = 30
MIN_ITERATIONS, MAX_ITERATIONS = 100, 1500
MAX_POSITIVE_WEIGHT = 20.0  # a handful of positives must not swamp the rest


class FrameClassifier:
    """P(yes | frame, state), a keypoint network with one output read as a probability."""

    def __init__(self, seed: int, architecture: KeypointArchitecture | None = None) -> None:
        self.net: KeypointPolicy = seeded_policy(architecture or KeypointArchitecture(), seed)
        self.seed = seed
        self.fitted = False

    def fit(
        self,
        data: LabelledDataset,
        yes: np.ndarray,
        *,
        epochs: float = EPOCHS,
        min_iterations: int = MIN_ITERATIONS,
        max_iterations: int = MAX_ITERATIONS,
    ) -> None:
        """Train on the dataset's frames and states (its labels are not used) to answer `yes`:
        `epochs` passes over them in batches of 64, within the iteration bounds."""
        yes = np.asarray(yes, dtype=bool)
        if yes.shape != (len(data),):
            raise ValueError(f"yes must hold one answer per frame ({len(data)}), got {yes.shape}")
        if len(data) == 0:
            raise ValueError("cannot fit a frame classifier on no frames")
        n = len(data)
        iterations = int(np.clip(epochs * n / BATCH, min_iterations, max_iterations))
        positives = int(yes.sum())
        weight = 1.0
        if 0 < positives < n:
            weight = min((n - positives) / positives, MAX_POSITIVE_WEIGHT)
        target = torch.from_numpy(yes.astype(np.float32))
        weights = torch.where(target > 0, torch.tensor(weight), torch.tensor(1.0))
        net = self.net
        states = preprocess.state_features(data.states)
        pooled = data.pooled(net.architecture.pool)
        measures = frame_measures(net, pooled, states)
        sampler = BatchSampler(n, min(BATCH, n), self.seed)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        net.train()
        try:
            for _ in range(iterations):
                idx = sampler.next()
                batch = {k: v[idx] for k, v in measures.items()}
                x = net.pooled_input(torch.from_numpy(pooled[idx]))
                out = net.forward_members(x, states[idx], **batch)[:, 0, 0]
                p = ((1.0 + out) / 2.0).clamp(1e-6, 1 - 1e-6)
                loss = F.binary_cross_entropy(p, target[idx], weight=weights[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        finally:
            net.eval()
        self.fitted = True

    def probabilities(self, data: LabelledDataset | np.ndarray, states: np.ndarray | None = None):
        """P(yes) for a dataset's frames, or for (N, 250, 250, 3) uint8 frames and their states."""
        out = predict(self.net, data, states)[:, 0].astype(np.float64)
        return (1.0 + out) / 2.0


def threshold_for_misses(
    p_yes: np.ndarray, yes: np.ndarray, max_miss: float, confidence: float | None = None
) -> float:
    """The decision threshold (say yes when p >= it) that misses at most `max_miss` of the
    positives among these held-out examples: their max_miss quantile, taken low. With fewer
    positives than 1 / max_miss to go by (too few to show a miss rate that low), 0: every frame
    is a yes (the safe answer, not a guess).

    With `confidence` (say 0.95), the threshold is one whose miss rate on new examples like these
    is at most max_miss with that probability: of n held-out positives, the m lowest may fall
    below it for the largest m with P(Binomial(n, max_miss) <= m) <= 1 - confidence (the share
    of positives below the (m+1)-th lowest is Beta(m+1, n-m) distributed). A small sample's
    point quantile misses far more than max_miss about half the time; this one rarely does, at
    the price of sending fewer states down. Too few positives for even m = 0: 0, as above."""
    positives = np.sort(np.asarray(p_yes, dtype=np.float64)[np.asarray(yes, dtype=bool)])
    n = positives.size
    if confidence is None:
        if n == 0 or (max_miss > 0 and n * max_miss < 1.0 - 1e-9):
            return 0.0
        missed = int(np.floor(max_miss * n))  # this many may fall below
        return float(positives[missed])
    allowed = np.flatnonzero(binom.cdf(np.arange(n), n, max_miss) <= 1.0 - confidence)
    return float(positives[allowed.max()]) if allowed.size else 0.0


def error_rates(p_yes: np.ndarray, yes: np.ndarray, threshold: float) -> dict[str, float | int]:
    """Miss rate (positives below the threshold) and false-alarm rate (negatives at or above)."""
    return decision_errors(np.asarray(p_yes) >= threshold, yes)


def decision_errors(said: np.ndarray, yes: np.ndarray) -> dict[str, float | int]:
    """Miss rate (positives said no) and false-alarm rate (negatives said yes) of decisions."""
    said = np.asarray(said, dtype=bool)
    yes = np.asarray(yes, dtype=bool)
    pos, neg = int(yes.sum()), int((~yes).sum())
    return {
        "positives": pos,
        "negatives": neg,
        "misses": int((~said & yes).sum()),
        "false_alarms": int((said & ~yes).sum()),
        "miss_rate": float((~said & yes).sum() / pos) if pos else 0.0,
        "false_alarm_rate": float((said & ~yes).sum() / neg) if neg else 0.0,
    }
