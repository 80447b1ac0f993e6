"""Model selection, per-dimension regularisation, extrapolation rules, region task frames, the
plain reference and the benchmark's table rows."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from benchmark_modules import load_benchmark
from doubles import region_demo
from scipy.stats import wilcoxon
from sklearn.exceptions import ConvergenceWarning, NotFittedError

from tt_viz.learn.candidates import Candidate, CandidateScore, SelectionError, SelectionFailure
from tt_viz.learn.estimator import Demonstration, ToolTissueModel
from tt_viz.learn.folds import blocked_folds, forward_folds, training_folds
from tt_viz.learn.reference import PlainReferenceModel
from tt_viz.learn.selection import AVERAGE_WINDOW, PLAIN, ModelSelection
from tt_viz.learn.task_frames import tissue_scale
from tt_viz.model import TPGMM, gmr
from tt_viz.pipeline import fit_model, run_pipeline
from tt_viz.records import Settings
from tt_viz.synthetic import make_demonstrations, session_input
from tt_viz.tissue.frames import TissueFrames, pca_frames, tissue_frames

tables = load_benchmark("accuracy_tables")
VARIANTS, paired_comparison = tables.VARIANTS, tables.paired_comparison
loso_splits, paper_split = tables.loso_splits, tables.paper_split
protocol_cases, protocol_rows, rows_from_cases = (
    tables.protocol_cases,
    tables.protocol_rows,
    tables.rows_from_cases,
)


def _identity_frames(T: int) -> TissueFrames:
    return TissueFrames(
        origin=np.zeros((T, 2)),
        angle=np.zeros(T),
        axes=np.broadcast_to(np.eye(2), (T, 2, 2)).copy(),
        spread=np.full((T, 2), 100.0),
    )


def _mixture_demo(rng: np.random.Generator, name: str, n_per: int = 60) -> Demonstration:
    """Samples of a known 3-component mixture over (t, x, y, angle), well separated."""
    t_mu = np.array([0.15, 0.5, 0.85])
    xy_mu = np.array([[100.0, 100.0], [300.0, 150.0], [200.0, 350.0]])
    ang_mu = np.array([0.0, 1.0, -1.0])
    k = np.repeat(np.arange(3), n_per)
    t = np.clip(t_mu[k] + rng.normal(0.0, 0.04, k.size), 0.0, 1.0)
    xy = xy_mu[k] + rng.normal(0.0, 4.0, (k.size, 2))
    ang = ang_mu[k] + rng.normal(0.0, 0.03, k.size)
    order = np.argsort(t)
    T = k.size
    return Demonstration(name, np.arange(T), t[order], xy[order], ang[order], _identity_frames(T))


def test_selection_recovers_the_true_number_of_components():
    rng = np.random.default_rng(0)
    demos = [_mixture_demo(rng, f"d{i}") for i in range(3)]
    sel = ModelSelection(
        (1, 2, 3, 4, 5, 6),
        reg_covar=(1e-3,),
        task_frame_sets=[(("tissue",), False)],
        preferred=None,
    ).fit(demos)
    assert sel.best_params_["n_components"] == 3
    r = sel.result_
    assert r.scheme == "leave-one-session-out" and len(r.folds) == 3
    ll = {s.candidate.n_components: s.heldout_ll for s in r.scores}
    assert ll[3] > ll[2] + 1.0 > ll[1] + 2.0  # too few components is clearly worse
    px = {s.candidate.n_components: s.heldout_px for s in r.scores}
    assert px[3] < 0.5 * px[2] and px[2] < px[1]  # and predicts clearly worse
    bic = {s.candidate.n_components: s.bic for s in r.scores}
    assert min(bic, key=bic.get) == 3  # BIC agrees on this well-separated mixture
    d = r.to_dict()
    assert d["chosen"]["n_components"] == 3 and len(d["candidates"]) == 6
    assert sum(c["chosen"] for c in d["candidates"]) == 1
    assert any("held-out ll" in line for line in r.table_lines())


def test_selection_prefers_the_preferred_candidate_on_near_ties():
    rng = np.random.default_rng(0)
    demos = [_mixture_demo(rng, f"d{i}") for i in range(3)]
    grid = {"reg_covar": (1e-3,), "task_frame_sets": [(("tissue",), False)]}
    pref = ModelSelection((3, 4), **grid, tie_tolerance=0.0).fit(demos)
    crit = {s.candidate.n_components: s.criterion for s in pref.result_.scores}
    assert min(crit.values()) == pytest.approx(2.0, abs=0.5)
    four = Candidate(4, 1e-3, ("tissue",), False)
    loose = ModelSelection((3, 4), **grid, tie_tolerance=10.0, preferred=four).fit(demos)
    assert loose.best_params_["n_components"] == 4
    fewest = ModelSelection((3, 4), **grid, tie_tolerance=10.0, preferred=None).fit(demos)
    assert fewest.best_params_["n_components"] == 3


def _score(c: Candidate, fold_px: list[float], fold_deg: list[float]) -> CandidateScore:
    """A candidate's score from its per-fold errors (equal-sized folds: pooled = mean)."""
    px, deg = float(np.mean(fold_px)), float(np.mean(fold_deg))
    return CandidateScore(
        c, px, deg, 0.0, (), None, 2, fold_px=tuple(fold_px), fold_deg=tuple(fold_deg)
    )


def test_the_k_standard_error_rule_keeps_the_preferred_unless_beaten_fold_by_fold():
    pref = Candidate(8, 1e-3, ("tissue",), True)
    other = Candidate(8, 1e-3, ("region:1",), False)
    deg = [2.0, 2.0, 2.0, 2.0]
    # The other candidate is better overall, but in one fold only: the per-fold score
    # differences (preferred - other, px / 4 px) are 0.75, 0, 0, -0.125: mean 0.156, SE 0.200.
    one_fold = [_score(pref, [7.0, 4.0, 4.0, 3.5], deg), _score(other, [4.0, 4.0, 4.0, 4.0], deg)]
    # Better in every fold by about as much: differences 0.25 +- 0.02, SE 0.01.
    every = [_score(pref, [5.0, 5.1, 4.9, 5.0], deg), _score(other, [4.0, 4.0, 4.0, 4.02], deg)]
    for scores, keep_at_1se in ((one_fold, True), (every, False)):
        ranked = ModelSelection()._rank(scores)
        assert ranked[0].criterion > ranked[1].criterion + 0.15  # beyond the tolerance
        assert ModelSelection()._pick(ranked, pref) == other  # the tolerance alone
        got = ModelSelection(tie_se=1.0)._pick(ranked, pref)
        assert got == (pref if keep_at_1se else other)
    # 0.156 is 0.78 SE: kept at 1 SE, not at 0.5 SE.
    assert ModelSelection(tie_se=0.5)._pick(ModelSelection()._rank(one_fold), pref) == other


def test_initialisations_compared_in_a_last_stage():
    rng = np.random.default_rng(0)
    demos = [_mixture_demo(rng, f"d{i}") for i in range(3)]
    grid = {"reg_covar": (1e-3,), "task_frame_sets": [(("tissue",), False)]}
    one = ModelSelection((3, 4), **grid).fit(demos)
    assert {s.stage for s in one.result_.scores} == {2} and "init" not in one.best_params_
    both = ModelSelection((3, 4), **grid, init=("quantile", "kmeans"), tie_tolerance=10.0)
    both.fit(demos)
    last = [s for s in both.result_.scores if s.stage == 4]
    assert [s.candidate.init for s in last] == [None, "kmeans"]  # its own (quantile), k-means
    assert last[0].heldout_px == next(
        s.heldout_px
        for s in both.result_.scores
        if s.stage == 2 and s.candidate == last[0].candidate
    )  # the stage-2 score reused
    assert both.result_.best == last[0].candidate  # its own wins the tie
    rows = both.result_.to_dict()["candidates"]
    assert [r["init"] for r in rows if r["stage"] == 4] == [None, "kmeans"]
    # k-means the model's own (model_params): the time bins are the alternative.
    km = ModelSelection(
        (3, 4), **grid, init=("quantile", "kmeans"), model_params={"init": "kmeans"}
    )
    assert [s.candidate.init for s in km.fit(demos).result_.scores if s.stage == 4] == [
        None,
        "quantile",
    ]


def test_blocked_folds_are_contiguous_and_cover_once():
    folds = blocked_folds(30, 4)
    cover = np.sum(folds, axis=0)
    assert np.all(cover == 1)
    for f in folds:
        idx = np.flatnonzero(f)
        assert np.all(np.diff(idx) == 1)
    with pytest.raises(ValueError, match="at least 2 frames per block"):
        blocked_folds(5, 4)


def test_forward_folds_score_beyond_the_fitted_times():
    folds = forward_folds(30, 3)
    assert len(folds) == 3
    ends = []
    for fit, score in folds:
        f, s = np.flatnonzero(fit), np.flatnonzero(score)
        assert f[0] == 0 and np.all(np.diff(f) == 1) and np.all(np.diff(s) == 1)
        assert s[0] == f[-1] + 1 and s.size == 30 // 5
        ends.append(s[-1])
    assert ends[-1] == 29 and np.all(np.diff(ends) == 6)
    with pytest.raises(ValueError, match="at least 2 frames"):
        forward_folds(7, 3)


def _small_scenes(n: int = 3, n_frames: int = 40):
    return make_demonstrations(n, n_frames=n_frames, seed=0)


def test_blocked_folds_of_one_session_never_hold_test_frames():
    scene = _small_scenes(1)[0]
    (demo,), (test,) = paper_split(scene, n_test=10)
    training = demo.subset(~test)
    scheme, folds = training_folds([training], n_blocks=3, time_folds="blocked")
    assert scheme == "blocked-time"
    train_frames = set(demo.frame[~test].tolist())
    seen = []
    for _, fit_on, score_on in folds:
        fit_f = set(fit_on[0].frame.tolist())
        score_f = set(score_on[0].frame.tolist())
        assert fit_f | score_f == train_frames and not fit_f & score_f
        seen += sorted(score_f)
    assert sorted(seen) == sorted(train_frames)


def test_forward_folds_of_one_session_never_hold_test_frames():
    scene = _small_scenes(1)[0]
    (demo,), (test,) = paper_split(scene, n_test=10)
    training = demo.subset(~test)
    scheme, folds = training_folds([training], n_blocks=3)
    assert scheme == "forward-chaining" and len(folds) == 3
    train_frames = set(demo.frame[~test].tolist())
    for _, fit_on, score_on in folds:
        fit_f = set(fit_on[0].frame.tolist())
        score_f = set(score_on[0].frame.tolist())
        assert (fit_f | score_f) <= train_frames and not fit_f & score_f
        assert min(score_f) > max(fit_f)  # scored beyond the fitted times, as the test is
    assert max(score_f) == max(train_frames)
    with pytest.raises(ValueError, match="time_folds must be one of"):
        training_folds([training], time_folds="random")


def _perturb_tool(scene, frames: slice, shift: float):
    """The scene's tracks with the tool landmarks (and any tool pose) moved in ``frames``."""
    tr = scene.tracks
    xy = tr.xy.copy()
    ann = scene.annotation
    tool = np.concatenate([ann.indices("tool_tip"), ann.indices("tool_shaft")])
    xy[frames, tool] += shift
    pose = tr.tool_pose
    if pose is not None:
        tip = pose.tip.copy()
        tip[frames] += shift
        pose = replace(pose, tip=tip)
    return replace(tr, xy=xy, tool_pose=pose)


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["paper", "loso"])
def test_selection_and_fit_never_see_held_out_data(protocol):
    scenes = _small_scenes(3)

    def run(shift: float):
        if protocol == "paper":
            s = scenes[0]
            inputs = [replace(session_input(s), tracks=_perturb_tool(s, slice(-10, None), shift))]
            settings = Settings(test_frames=10)
        else:
            inputs = [
                replace(
                    session_input(s, held_out=i == 2),
                    tracks=_perturb_tool(s, slice(None), shift) if i == 2 else s.tracks,
                )
                for i, s in enumerate(scenes)
            ]
            settings = Settings()
        sel = ModelSelection((2, 3), reg_covar=(1e-3, 1e-2), n_blocks=3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            return run_pipeline(inputs, ToolTissueModel(), settings, selection=sel)

    a, b = run(0.0), run(25.0)
    assert a.metrics["model_selection"] == b.metrics["model_selection"]
    np.testing.assert_array_equal(a.model.tpgmm_.means_, b.model.tpgmm_.means_)
    np.testing.assert_array_equal(a.model.tpgmm_.covariances_, b.model.tpgmm_.covariances_)
    assert a.metrics["test"]["position_px"] != b.metrics["test"]["position_px"]


def test_relative_regularisation_leaves_the_time_spread_of_components_right():
    # Bug: one absolute reg_covar added to time (in [0, 1]) and to pixels alike.
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 400)
    x = 300.0 * t + rng.normal(0.0, 5.0, t.size)
    Z = np.column_stack([t, x])[:, None, :]
    true_var = (1.0 / 4) ** 2 / 12  # each of 4 equal time bins
    absolute = TPGMM(4, init="quantile", reg_covar=1.0, max_iter=5, min_iter=5)
    relative = TPGMM(
        4, init="quantile", reg_covar=1e-2, reg_type="relative", max_iter=5, min_iter=5
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        absolute.fit(Z)
        relative.fit(Z)
    assert np.all(absolute.covariances_[:, 0, 0, 0] > 1.0)  # time swamped (true 0.004)
    rel_var = relative.covariances_[:, 0, 0, 0]
    # The bins' own spread (EM softens the bins a little) plus 1 % of var(t): the same order.
    assert np.all((rel_var > 0.9 * true_var) & (rel_var < 2.5 * true_var))
    np.testing.assert_allclose(relative.reg_covar_, 1e-2 * Z.var(axis=0))


def _two_component_model() -> TPGMM:
    """A fitted-by-hand TPGMM over (t, x), one frame; training range t in [0, 1]."""
    m = TPGMM(2)
    m.weights_ = np.array([0.5, 0.5])
    m.means_ = np.array([[[0.25, 0.0]], [[0.75, 1.0]]])
    m.covariances_ = np.array([[[[0.01, 0.01], [0.01, 0.02]]], [[[0.01, -0.01], [-0.01, 0.02]]]])
    m.data_min_ = np.array([[0.0, -1.0]])
    m.data_max_ = np.array([[1.0, 2.0]])
    m.n_frames_, m.n_features_ = 1, 2
    return m


def test_extrapolation_rules_beyond_the_training_range():
    m = _two_component_model()
    A, b = np.eye(2)[None], np.zeros((1, 2))
    t = np.array([-0.3, 0.5, 1.0, 1.4])

    def run(rule):
        return m.predict(t, A, b, extrapolation=rule).mean[:, 0]

    w, mu, S = m.weights_, m.means_[:, 0], m.covariances_[:, 0]
    plain = gmr(w, mu, S, t[:, None], [0], [1])[0][:, 0]
    np.testing.assert_allclose(run("gmr"), plain)
    edge = gmr(w, mu, S, np.array([[0.0], [1.0]]), [0], [1])[0][:, 0]
    np.testing.assert_allclose(run("clamp"), [edge[0], plain[1], plain[2], edge[1]])
    # last: the nearest component's slope S_xt / S_tt (+1 at the start, -1 at the end).
    np.testing.assert_allclose(run("last"), [edge[0] - 0.3, plain[1], plain[2], edge[1] - 0.4])
    # velocity: the GMR mean's slope over the last 5 % of the range.
    ends = gmr(w, mu, S, np.array([[0.0], [0.05], [0.95], [1.0]]), [0], [1])[0][:, 0]
    v0, v1 = (ends[1] - ends[0]) / 0.05, (ends[3] - ends[2]) / 0.05
    np.testing.assert_allclose(
        run("velocity"), [edge[0] - 0.3 * v0, plain[1], plain[2], edge[1] + 0.4 * v1]
    )
    cov = m.predict(t, A, b, extrapolation="velocity").covariance
    cov_clamp = m.predict(t, A, b, extrapolation="clamp").covariance
    np.testing.assert_allclose(cov, cov_clamp)  # the edge's covariance is kept
    with pytest.raises(ValueError, match="extrapolation must be one of"):
        m.predict(t, A, b, extrapolation="linear")


def test_a_tool_fixed_to_one_region_is_predicted_exactly_in_that_region_frame():
    rng = np.random.default_rng(1)
    demos = [region_demo(rng, f"d{i}") for i in range(4)]
    new = region_demo(rng, "new")

    def error(frames):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            m = ToolTissueModel(2, task_frames=frames).fit(demos)
        p = m.predict(new)
        return np.linalg.norm(p.xy - new.tool_xy, axis=1).max(), m

    err_region, m = error(("region:1",))
    err_tissue, _ = error(("tissue",))
    assert err_region < 0.5 and err_tissue > 5.0
    assert not m.predict(new).extrapolated.any()
    with pytest.raises(ValueError, match="2 regions"):
        ToolTissueModel(2, task_frames=("region:2",)).fit(demos)


@pytest.mark.slow
def test_plain_reference_on_a_small_case():
    rng = np.random.default_rng(2)
    demos = [region_demo(rng, f"d{i}") for i in range(3)]
    ref = PlainReferenceModel(3).fit(demos)
    assert ref.n_training_frames_ == 180 and ref.gmm_.means_.shape == (3, 5)
    p = ref.predict(demos[0])
    assert p.xy.shape == (60, 2) and p.frame_xy.shape == (1, 60, 2)
    # In its own frame the reference reproduces the training path's mean closely.
    err = np.linalg.norm(p.xy - demos[0].tool_xy, axis=1).mean()
    assert err < 40.0
    with pytest.raises(NotFittedError, match="not fitted"):
        PlainReferenceModel().predict(demos[0])


@pytest.mark.slow
def test_every_benchmark_row_on_a_small_case():
    scenes = _small_scenes(3, 40)
    loso = protocol_rows(loso_splits(scenes), n_components=3)
    paper = protocol_rows([paper_split(scenes[0], 8)], n_components=3)
    for rows in (loso, paper):
        assert [r.model for r in rows] == list(VARIANTS)
        for r in rows:
            assert np.isfinite([r.train_px, r.test_px, r.train_deg, r.test_deg]).all()
            assert r.worst_test_px >= r.test_px and r.ratio > 0
    # The cases behind the rows: one per held-out session, their means the rows' figures.
    two = {k: VARIANTS[k] for k in ("plain reference", "tissue scaled")}
    cases = protocol_cases(loso_splits(scenes), 3, two)
    assert {k: v.shape for k, v in cases.items()} == {k: (3, 4) for k in two}
    for r in rows_from_cases(cases):
        expected = next(x for x in loso if x.model == r.model)
        assert r == expected
        assert r.worst_test_px == cases[r.model][:, 1].max()


def test_paired_comparison_against_direct_computation():
    rng = np.random.default_rng(5)
    ref = rng.uniform(5, 15, 25)
    d = rng.normal(-0.5, 1.0, 25)
    p = paired_comparison(ref + d, ref, n_boot=4000, seed=1)
    assert p.n == 25
    assert p.difference == pytest.approx(d.mean(), abs=1e-12)
    assert p.model_mean == pytest.approx((ref + d).mean()) and p.reference_mean == ref.mean()
    assert p.relative == pytest.approx(d.mean() / ref.mean())
    assert (p.wins, p.losses) == (int((d < 0).sum()), int((d > 0).sum()))
    assert p.p_value == pytest.approx(wilcoxon(d).pvalue)
    # The bootstrap interval brackets the mean and is about 2 x 1.96 standard errors wide.
    se = d.std(ddof=1) / np.sqrt(d.size)
    assert p.ci[0] < p.difference < p.ci[1]
    assert p.ci[1] - p.ci[0] == pytest.approx(2 * 1.96 * se, rel=0.2)
    # A constant shift: a degenerate interval at the shift, every case lost.
    q = paired_comparison(ref + 0.25, ref)
    assert q.ci == pytest.approx((0.25, 0.25)) and (q.wins, q.losses) == (0, 25)
    same = paired_comparison(ref, ref)
    assert same.difference == 0 and same.p_value == 1.0 and (same.wins, same.losses) == (0, 0)
    with pytest.raises(ValueError, match="one shape"):
        paired_comparison(ref, ref[:-1])


def test_an_averaged_model_predicts_the_mixture_of_its_members():
    rng = np.random.default_rng(3)
    demos = [region_demo(rng, f"d{i}") for i in range(3)]
    sets = [(("region:1",), True), (("tissue", "region:0"), True)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        avg = ToolTissueModel(4, average_frames=[*sets, (("tissue",), False), sets[0]]).fit(demos)
        alone = [ToolTissueModel(4, task_frames=f, scale=sc).fit(demos) for f, sc in sets]
        own = ToolTissueModel(4).fit(demos)
    # Its own set and the repeat left out; each member the model's settings in its frames.
    assert [(m.task_frames, m.scale) for m in avg.members_] == sets
    assert all(m.n_components == 4 and m.average_frames == () for m in avg.members_)
    d = demos[0]
    members = [own.predict(d), *(m.predict(d) for m in alone)]
    p = avg.predict(d)
    xy = sum(q.xy for q in members) / 3
    np.testing.assert_allclose(p.xy, xy)
    second = sum(q.xy_covariance + np.einsum("ti,tj->tij", q.xy, q.xy) for q in members) / 3
    np.testing.assert_allclose(p.xy_covariance, second - np.einsum("ti,tj->tij", xy, xy))
    s, c = sum(np.sin(q.angle) for q in members), sum(np.cos(q.angle) for q in members)
    np.testing.assert_allclose(p.angle, np.arctan2(s, c))
    dev = [np.angle(np.exp(1j * (q.angle - p.angle))) for q in members]
    var = sum(q.angle_std**2 + e**2 for q, e in zip(members, dev, strict=True)) / 3
    np.testing.assert_allclose(p.angle_std, np.sqrt(var))
    # The task frames, the per-frame predictions and the samples are the model's own.
    assert avg.task_frames_ == ("tissue",)
    np.testing.assert_array_equal(p.frame_xy, members[0].frame_xy)
    np.testing.assert_array_equal(avg.tpgmm_.means_, own.tpgmm_.means_)
    # The members' fits go through the mapper given, one job each, to the same models.
    calls = []

    def mapper(fn, jobs):
        jobs = list(jobs)
        calls.append(len(jobs))
        return [fn(j) for j in reversed(jobs)][::-1]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        mapped = ToolTissueModel(4, average_frames=sets).fit(demos, mapper=mapper)
    assert calls == [2]
    np.testing.assert_array_equal(mapped.predict(d).xy, p.xy)
    with pytest.raises(ValueError, match="pairs"):
        ToolTissueModel(4, average_frames=[("tissue",)]).fit(demos)
    with pytest.raises(ValueError, match="task frames must be distinct names"):
        ToolTissueModel(4, average_frames=[(("liver",), True)]).fit(demos)


def test_selection_averages_the_frame_sets_within_its_window():
    rng = np.random.default_rng(3)
    demos = [region_demo(rng, f"d{i}") for i in range(3)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        single = ModelSelection(reg_covar=(1e-3,), average=None).fit(demos)
        default = ModelSelection(reg_covar=(1e-3,)).fit(demos)
        wide = ModelSelection(reg_covar=(1e-3,), average=np.inf).fit(demos)
        none = ModelSelection(reg_covar=(1e-3,), average=-1.0).fit(demos)
    assert "average_frames" not in single.best_params_
    assert wide.result_.best == single.result_.best  # the same choice, averaged
    best = single.result_.best
    # The plain reference is scored in stage 1 but never averaged (its own settings).
    assert any(s.candidate == replace(PLAIN, n_components=8) for s in single.result_.scores)
    stage1 = [
        s for s in single.result_.scores if s.stage == 1 and s.candidate.task_frames != ("pca",)
    ]
    others = {(s.candidate.task_frames, s.candidate.scale) for s in stage1} - {
        (best.task_frames, best.scale)
    }
    assert set(wide.best_params_["average_frames"]) == others and len(others) >= 3
    crit = [
        next(s.criterion for s in stage1 if (s.candidate.task_frames, s.candidate.scale) == fs)
        for fs in wide.result_.averaged
    ]
    assert crit == sorted(crit)  # best-scored first
    assert none.best_params_["average_frames"] == () and none.result_.averaged == ()
    # The default window: the frame sets within AVERAGE_WINDOW of the best stage-1 score.
    top = min(s.criterion for s in stage1)
    within = {
        (s.candidate.task_frames, s.candidate.scale)
        for s in stage1
        if s.criterion <= top + AVERAGE_WINDOW
    } - {(best.task_frames, best.scale)}
    assert set(default.best_params_["average_frames"]) == within
    assert default.result_.average == AVERAGE_WINDOW == 0.3
    table = wide.result_.to_dict()
    assert table["average"] == np.inf and len(table["averaged_with"]) == len(others)
    assert wide.result_.table_lines()[-1].startswith("  * averaged with")
    model = ToolTissueModel(**wide.best_params_).fit(demos)
    assert len(model.members_) == len(others)


def test_a_selection_that_cannot_score_falls_back_to_the_papers_model():
    # Nine training frames: too few for the forward-chaining folds of one session (10). The
    # run fits the paper's model (tissue frame, unscaled) with at most a component per 4 frames.
    rng = np.random.default_rng(0)
    demo = _mixture_demo(rng, "short", n_per=3)
    with pytest.raises(SelectionError, match="needs 10 training frames"):
        ModelSelection().fit([demo])
    model = ToolTissueModel(n_components=8)
    with pytest.warns(UserWarning, match="model selection failed .*paper's model"):
        chosen = fit_model([demo], model, selection=ModelSelection())
    assert isinstance(chosen, SelectionFailure)
    assert model.n_components == 2 and model.task_frames_ == ("tissue",) and not model.scale
    assert model.average_frames == ()
    assert np.isfinite(model.predict(demo).xy).all()
    block = chosen.to_dict()
    assert "needs 10 training frames" in block["failed"]
    assert block["fallback"]["frames"] == ["tissue"] and block["fallback"]["n_components"] == 2
    # Every candidate failing in its folds (the tool seen in two frames only): the same.
    longer = _mixture_demo(rng, "sparse", n_per=10)
    seen = np.zeros(len(longer), bool)
    seen[[3, 25]] = True
    sparse = replace(longer, tool_visible=seen)
    with pytest.warns(UserWarning, match="every candidate failed"):
        chosen = fit_model([sparse], ToolTissueModel(), selection=ModelSelection())
    assert chosen.fallback.n_components == 1


def test_the_plain_reference_is_a_candidate_and_final_where_chosen():
    # A tool fixed in the per-frame PCA frame of a layout that shears (its principal axis turns
    # further than its rotation): the plain reference's frame predicts it, the tissue frame's
    # does not; the selection picks it and keeps its own settings.
    rng = np.random.default_rng(7)
    base = np.array([[-120.0, -10.0], [-40.0, 30.0], [40.0, -30.0], [120.0, 10.0]])
    demos = []
    for i in range(3):
        T = 60
        t = np.linspace(0.0, 1.0, T)
        A = np.tile(np.eye(2), (T, 1, 1))
        A[:, 1, 0] = np.linspace(0.0, 0.35, T) * (1 + 0.3 * i)
        means = np.einsum("tij,kj->tki", A, base) + np.array([320.0, 240.0])
        means += rng.normal(scale=0.3, size=means.shape)
        pca = pca_frames(means)
        local = np.column_stack([60.0 * t - 30.0, 20.0 * np.sin(3 * t)])
        xy = pca.origin + np.einsum("tij,tj->ti", pca.axes, local * tissue_scale(pca)[:, None])
        angle = pca.angle + 0.4 + 0.2 * t
        frames = tissue_frames(means)
        demos.append(Demonstration(f"d{i}", np.arange(T), t, xy, angle, frames, region_means=means))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sel = ModelSelection().fit(demos)
    assert sel.result_.best == replace(PLAIN, n_components=8)
    assert {s.stage for s in sel.result_.scores} == {1}
    assert (
        sel.best_params_["task_frames"] == ("pca",) and sel.best_params_["reg_type"] == "absolute"
    )
    assert sel.best_params_["average_frames"] == ()
    # Without it the same demonstrations choose a tissue frame that errs by degrees.
    tissue = ModelSelection(plain=False).fit(demos)
    scores = {s.candidate: s for s in sel.result_.scores}
    assert scores[sel.result_.best].heldout_deg < 0.3 * min(
        s.heldout_deg for s in tissue.result_.scores if s.stage == 1
    )


def test_the_extrapolation_stage_runs_only_when_rules_are_given():
    # One session (forward-chaining folds): by default the velocity rule is kept without a
    # stage of its own; given several rules, they are compared for the chosen candidate.
    rng = np.random.default_rng(4)
    demo = _mixture_demo(rng, "one", n_per=40)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        default = ModelSelection(n_components=(3,), reg_covar=(1e-3,)).fit([demo])
        rules = ModelSelection(
            n_components=(3,), reg_covar=(1e-3,), extrapolation=("velocity", "gmr")
        ).fit([demo])
    assert default.result_.scheme == "forward-chaining"
    assert 3 not in {s.stage for s in default.result_.scores}
    assert default.best_params_["extrapolation"] == "velocity"
    third = [s.candidate.extrapolation for s in rules.result_.scores if s.stage == 3]
    assert third == ["velocity", "gmr"]
