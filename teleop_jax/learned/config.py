"""Settings of the network-causal recipe (`train --recipe causal`), with presets.

The member architectures follow the paper's Table 4 at ``paper`` size; ``small`` is what a
2-core machine trains on the paper dataset at stride 1 in minutes; ``tiny`` is the tests'.
Every dataclass is frozen: the network and training settings key the compiled programs.
"""

from __future__ import annotations

import dataclasses

from ..errors import UserError
from ..models.config import MetaConfig, ProphetConfig
from .model import check_trust
from .train import SequenceConfig

MEMBERS = ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm", "gbt")        # every member a side can have
DEFAULT_MEMBERS = ("prophet_lstm", "lstm_kmeans_rf", "cnn_lstm")
# Time constants (s) of the linear member's filter bank when it has one (`model.filter_update`): first-order
# low-pass filters of the standardised feature rows, from about one step to half a second.
FILTER_TAUS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)


@dataclasses.dataclass(frozen=True)
class CausalConfig:
    window: int = 32                      # feature rows a side keeps (the linear member's short history)
    ridge_alpha: float = 1.0              # on standardised features and targets
    # The linear column's long history: a second ridge on the window and the states of first-order
    # low-pass filters of the feature rows at these time constants (s), O(1) per step, while the
    # residual members stay on the window-only ridge; () for none. Measured (test R² N1 / M2): the
    # linear column on the demo's data 88.6 / 87.7 % without, 95.1 / 93.9 % with; on the paper
    # dataset 84.0 / 82.4 % without, 94.7 / 92.4 % with (a ridge on a 200-step window: 94.3 /
    # 92.4 %). The small preset's stack 96.0 / 95.1 % → 96.7 / 95.1 % (master validation MSE
    # 0.079 → 0.071, a blend of CNN-LSTM and the linear column). With the members on top of the
    # filter-bank ridge instead they learned worse (stack 95.2 / 94.1 %).
    filter_taus: tuple = FILTER_TAUS
    members: tuple = DEFAULT_MEMBERS
    n_folds: int = 5
    # networks
    lstm_units: int = 24                  # LSTM of LSTM-KMeans-RF
    prophet_lstm_units: int = 16          # residual LSTM of Prophet-LSTM
    dropout: float = 0.0
    cnn_filters: int = 16
    cnn_kernel: int = 5
    cnn_pool: int = 2
    cnn_units: int = 24
    cnn_dense: int = 16
    # hybrids
    prophet: ProphetConfig = ProphetConfig(growth="flat", n_changepoints=5)
    n_clusters: int = 5
    n_estimators: int = 30
    max_depth: int = 12
    tab_lags: int = 1
    forest_rows: int = 0                  # cap on the forest's training rows (0: all)
    # The gradient-boosted member (`gbt`, not in the default members): XGBoost on `model.gbt_features`
    # on top of the window-only ridge, out of fold, its training rows capped at `gbt_rows` (0: all).
    # Measured at the small preset (demo data; members linear + gbt only, these settings): gbt's
    # column 97.8 / 97.6 % test R² (the default stack of the three networks: 96.7 / 95.1 %), the
    # combination's validation MSE 0.055 / 0.063 (the default's 0.071 / 0.111); but its 2 × 6 fits
    # took 116 s on 2 loaded cores, about the whole default fit's time: not negligible, so not a
    # default member (`train --learners prophet_lstm,lstm_kmeans_rf,cnn_lstm,gbt` or `[causal]
    # members`). At the paper preset (linear + gbt only): gbt 97.3 / 97.5 %, below the default
    # stack's 98.2 / 97.6 %, its fits 217 s on 2 loaded cores (over the ~2 min a member may cost).
    gbt: MetaConfig = MetaConfig(n_estimators=100, learning_rate=0.2, max_depth=6, n_jobs=2)
    gbt_rows: int = 20_000
    train: SequenceConfig = SequenceConfig()
    meta: MetaConfig = MetaConfig(n_estimators=100, learning_rate=0.1, max_depth=4)
    combinations: tuple = ("select", "blend", "xgboost")
    # A cheaper candidate is taken when its validation MSE is within this fraction of the best and
    # no worse than the best single member (cost: local < linear < members < blend < xgboost):
    # XGBoost's trees cost more per control step than all the networks together.
    tolerance: float = 0.02
    # The residual is trusted where the training data had the received sample's lateness: in full
    # up to trust[0] standard deviations of the training lateness above its mean, fading linearly
    # to none at trust[1], where the channel is the exact modified wave law. An empty tuple trusts
    # it everywhere.
    trust: tuple = (3.0, 4.0)

    def __post_init__(self):
        unknown = [m for m in self.members if m not in MEMBERS]
        if unknown:
            raise UserError(f"unknown causal member(s) {unknown}; known: {', '.join(MEMBERS)}")
        if self.cnn_kernel > self.window or self.tab_lags > self.window:
            raise UserError(f"cnn_kernel ({self.cnn_kernel}) and tab_lags ({self.tab_lags}) must fit in the "
                            f"window ({self.window})")
        try:
            taus = tuple(float(x) for x in self.filter_taus)
        except (TypeError, ValueError):
            taus = (-1.0,)
        if not all(x > 0 for x in taus):
            raise UserError(f"filter_taus must be positive time constants in seconds, got {self.filter_taus!r}")
        object.__setattr__(self, "filter_taus", taus)
        if self.n_folds < 2 or self.window < 1:
            raise UserError("n_folds must be >= 2 and window >= 1")
        if not self.tolerance >= 0:
            raise UserError(f"tolerance must be >= 0, got {self.tolerance}")
        object.__setattr__(self, "trust", check_trust(self.trust))
        if not set(self.combinations) <= {"select", "blend", "xgboost"} or "select" not in self.combinations:
            raise UserError("combinations must include 'select' (so the stack is never worse than its best member "
                            "on the held-out slice) and may add 'blend' and 'xgboost'")


def preset(name: str, seed: int = 0) -> CausalConfig:
    if name == "tiny":
        return CausalConfig(window=8, lstm_units=6, prophet_lstm_units=4, cnn_filters=4, cnn_kernel=3, cnn_units=6,
                            cnn_dense=4, prophet=ProphetConfig(growth="flat", n_changepoints=3), n_clusters=3,
                            n_estimators=5, max_depth=6, forest_rows=4000,
                            train=SequenceConfig(learning_rate=1e-2, batch_size=8, chunk=64, burn_in=32, max_epochs=3,
                                                 patience=2, seed=seed),
                            meta=MetaConfig(n_estimators=10, learning_rate=0.3, max_depth=3, random_state=seed))
    if name == "small":
        return CausalConfig(forest_rows=50_000, train=SequenceConfig(max_epochs=20, patience=3, seed=seed),
                            meta=MetaConfig(n_estimators=100, learning_rate=0.1, max_depth=4, random_state=seed))
    if name == "paper":
        return CausalConfig(window=32, lstm_units=64, prophet_lstm_units=64, dropout=0.3, cnn_filters=64, cnn_kernel=5,
                            cnn_pool=2, cnn_units=100, cnn_dense=50, n_clusters=5, n_estimators=150, max_depth=20,
                            prophet=ProphetConfig(growth="flat"),
                            train=SequenceConfig(learning_rate=1e-3, max_epochs=50, patience=5, seed=seed),
                            meta=MetaConfig(random_state=seed))
    raise UserError(f"unknown preset {name!r}; choose from tiny, small, paper")
