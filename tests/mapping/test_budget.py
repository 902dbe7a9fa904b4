"""CPU budget sizing: a smaller budget picks fewer particles; the filter adapts online."""

from __future__ import annotations

import numpy as np

from carslam.mapping import SlamConfig, SlamFilter
from carslam.mapping.budget import ParticleBudget

from . import synth


def _fed(cores: float, fixed_s: float = 0.002, per_particle_s: float = 0.0005) -> ParticleBudget:
    b = ParticleBudget(
        cores, scan_rate_hz=5.0, n_min=5, n_max=200, n_initial=30, max_growth=float("inf")
    )
    for k in range(60):
        n = 20 + (k % 3) * 10  # the count varied: the fixed part can be separated
        b.record(fixed_s + per_particle_s * n, n, processed=True)
    return b


def test_smaller_budget_fewer_particles() -> None:
    chosen = [_fed(c).choose() for c in (0.05, 0.1, 0.25, 0.5)]
    assert chosen == sorted(chosen) and len(set(chosen)) == 4
    # the choice keeps the modelled load within the budget: (a + b N) * rate <= cores
    for cores, n in zip((0.05, 0.1, 0.25, 0.5), chosen):
        assert (0.002 + 0.0005 * n) * 5.0 <= cores + 1e-12
        assert (0.002 + 0.0005 * (n + 1)) * 5.0 > cores - 1e-9 or n == 200
    a, b = _fed(0.1).cost_model()
    assert abs(a - 0.002) < 1e-9 and abs(b - 0.0005) < 1e-12


def test_clamped_and_skipped_scans_leave_room() -> None:
    assert _fed(0.001).choose() == 5  # below the minimum: clamped
    assert _fed(50.0).choose() == 200
    b = ParticleBudget(0.1, 5.0, n_min=1, n_max=1000, n_initial=10, max_growth=float("inf"))
    for _ in range(200):
        b.record(0.0005 * 10, 10, processed=True)
        for _ in range(3):
            b.record(0.0, 10, processed=False)  # only one scan in four is processed
    assert 0.2 < b.processed_fraction < 0.3
    # a processed scan may take ~4 scan periods of budget
    assert b.choose() > 2.5 * (0.1 / 5.0) / 0.0005
    assert ParticleBudget(0.0, 5.0, 1, 10, 7).choose() == 7  # disabled: the initial count


def test_growth_is_limited_per_choice_and_shrinking_is_not() -> None:
    """Cheap first scans must not send the count straight to the maximum."""
    b = ParticleBudget(0.5, scan_rate_hz=5.0, n_min=5, n_max=1000, n_initial=30)
    for _ in range(5):
        b.record(0.0001 * 30, 30, processed=True)  # an almost empty map: very cheap
    assert b.choose() == 60  # the model alone would allow 1000
    chosen = []
    n = 30
    for _ in range(20):
        # the true cost: 1 ms per particle -> the budget allows 100
        for _ in range(3):
            b.record(0.001 * n, n, processed=True)
        n = b.choose()
        chosen.append(n)
    # doubling at most, then settling onto the true allowance (the cheap start is forgotten)
    assert chosen[0] == 60 and all(c2 <= 2 * c1 for c1, c2 in zip([30, *chosen], chosen))
    assert max(chosen) <= 125 and 98 <= chosen[-1] <= 103, chosen
    # a sudden rise in cost shrinks the count at once, not by halves
    for _ in range(40):
        b.record(0.01 * n, n, processed=True)
    assert b.choose() <= 20  # from about 100 in one choice (halving would stop at 50)


def test_filter_picks_fewer_particles_for_smaller_budget() -> None:
    counts = {}
    for cores in (0.002, 4.0):
        cfg = SlamConfig(
            particles=10, particles_min=2, particles_max=40, cpu_budget_cores=cores,
            resample_threshold=1.0, threads=1, match_beam_skip=2,
        )  # fmt: skip
        f = SlamFilter(cfg, seed=1)
        poses = synth.drive(12, turn_rad=0.03)
        for k, pose in enumerate(poses):
            scan = synth.make_scan(synth.room_segments(), pose, n_bins=90, source_index=k)
            u = f.process(scan, synth.odom(pose))
        counts[cores] = u.n_particles
        st = f.stats()
        assert st["resamplings"] > 0 and st["cost_per_particle_s"] > 0.0
        assert st["particles_chosen"] == u.n_particles or st["particles_chosen"] >= 2
    assert counts[0.002] == 2
    assert counts[4.0] == 40
    assert np.isfinite(counts[4.0])
