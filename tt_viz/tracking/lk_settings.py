"""The LK tracker's settings: one frozen, validated object (see :mod:`tt_viz.tracking.lk` for
what each stage of the tracker does with them)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2

__all__ = ["LKSettings"]


@dataclass(frozen=True)
class LKSettings:
    """Settings of :class:`~tt_viz.tracking.lk.LKTracker`; ``LKSettings()`` are its defaults.

    Validated once, on construction (:class:`ValueError` on an inconsistent set).

    Attributes
    ----------
    window : int
        LK window side, pixels (odd, >= 3); also the side of the matched patches.
    levels : int
        Pyramid levels above the full image (OpenCV's ``maxLevel``), >= 0.
    fb_threshold : float
        Largest forward–backward error of a trusted frame-to-frame flow (and of the translation
        search that widens a re-find), pixels (> 0).
    fb_lost : float
        A flow whose forward–backward error exceeds this (or that LK could not compute) has lost
        its point: evidence of occlusion unless the point is re-found, pixels
        (>= ``fb_threshold``).
    drift_tol : float
        Largest correction of a flow estimate by the anchor match, pixels (> 0).
    refind_radius : float
        Largest distance between a point's neighbour estimate and its re-found position, pixels
        (> 0).
    refine_every : int
        Anchor every point against the query frame every this many frames (1 = each frame;
        untrusted and occluded points are looked for every frame).
    refind_levels : int
        Pyramid levels of the translation search that widens a re-find.
    mask_margin : float
        A point within this distance of the tool mask is occluded, pixels (>= 0).
    trust_margin : float or None
        A frame-to-frame flow within this distance of the tool is not trusted, pixels (>= 0;
        None: the window side); such points move with their neighbours and are re-found by the
        masked match.
    neighbours : int
        Neighbours used to move an untrusted or occluded point.
    neighbour_ridge : float
        Ridge penalty of the neighbours' affine fit, dimensionless (see
        :func:`~tt_viz.tracking.neighbours.neighbour_displacement`).
    coherence_tol : float or None
        A flow is untrusted when it differs from its neighbours' (leave-one-out) motion by more
        than this many pixels in one frame *and* by more than ``coherence_factor`` times the
        median difference of its group; None = no coherence check.
    coherence_factor : float
        See ``coherence_tol``, dimensionless.
    own_after : int
        A point whose flow disagrees with its group's (the coherence check) but whose own
        appearance follows it (the patch at the flow correlates at least ``update_ncc`` with the
        point's recent appearance, and by ``own_margin`` better than at its group's estimate)
        for this many frames in a row is followed on its own evidence from then on: its own
        flow, forward–backward check and templates, not pulled to its group, nor used to move
        or check the group's other points (0: never). A tissue label on an instrument, tissue
        moving unlike its region.
    own_margin : float
        See ``own_after``.
    own_rejoin : int
        A point followed on its own evidence whose flow agrees with its group's (within
        ``coherence_tol``) for this many frames in a row rejoins its group.
    own_confidence : float
        Factor on the confidence of a point followed on its own evidence (in (0, 1]).
    search_px : float
        A lost point (hidden, or its flow lost) whose estimate nothing covers is looked for
        afresh by an exhaustive search of its templates within this radius of the estimate,
        pixels ...
    search_growth : float
        ... plus this many pixels for every frame it has been hidden ...
    search_max : float
        ... up to this radius, pixels (0: no search).
    search_margin : float
        A search's best place counts only where it correlates by this much better than the best
        place three grid steps or more away (a repeated texture is not a re-acquisition).
    min_ncc : float
        Least normalised cross-correlation of an accepted template match (anchor or re-find).
    sure_ncc : float
        A match at least this good may move a tracked point by up to ``refind_radius``.
    jump_ncc : float
        A point whose patch correlates less than this with its adaptive template (its appearance
        in the last frame where it was tracked with confidence) has been covered: occluded.
    update_ncc : float
        The adaptive template is renewed where the point is tracked and correlates at least this
        well with it (``-1 <= jump_ncc < update_ncc <= 1``).
    min_isotropy : float
        Least ratio of the smaller to the larger eigenvalue of a matched patch's structure
        tensor: an edge-like patch pins the position across the edge only.
    min_support : float
        Least fraction of a patch's (Gaussian) weight off the tool and highlights and inside the
        image for a match to count, or for its appearance to be judged.
    edge_px : int
        Matches leave out pixels within this distance of the tool mask (its outline and shadow),
        pixels.
    patch_step : int
        Sample spacing of the matched patches over the ``window``, pixels.
    normalise_sigma : float
        Scale of the local contrast normalisation, pixels (>= 0; 0 = plain grey levels, scaled
        to the query frame's mean brightness over the tissue).
    normalise_floor : float
        Least local standard deviation of the normalisation, grey levels: flat areas are not
        amplified into noise (see :func:`~tt_viz.tracking.preprocess.normalise_contrast`).
    min_group : int
        A group of fewer points than this (with ``groups``, e.g. the tool landmarks tracked
        without masks beside the tissue) has too few points to check one another: two or more
        are one rigid instrument, tracked together by its appearance between them
        (:mod:`~tt_viz.tracking.rigid`); a point alone is tracked by plain pyramidal LK on the
        plain grey frames (kept where LK loses it, hidden where it fails the forward–backward
        check or leaves the image).
    group_half : float
        Half width of the strip around a rigid group's polyline (tip to shaft) that its
        instrument is matched by, pixels (> 0): inside the instrument's outline.
    group_levels : int
        Pyramid levels of a rigid group's match (>= 0); its exhaustive re-detection runs one
        level coarser.
    group_ncc : float
        A rigid group is found where its match correlates at least this well with the annotated
        strip; hidden elsewhere.
    group_search_px : float
        Radius of a rigid group's re-detection around its last pose, pixels, plus twice its last
        frame-to-frame speed, plus this much more for every frame it has been lost.
    glare_value : int
        Specular highlights are pixels at least this bright (HSV value, 0–255) ...
    glare_saturation : int
        ... and at most this saturated (HSV saturation, 0–255); they are left out of every patch
        comparison.
    match_iterations : int
        Gauss–Newton steps of the affine template match.
    match_tol : float
        Convergence tolerance of the affine template match, pixels.
    max_iter : int
        LK termination criterion: most iterations per pyramid level.
    epsilon : float
        LK termination criterion: least update, pixels.
    memory_mb : float
        Budget for the frames held during the backward pass (query frame after 0), megabytes.
    """

    window: int = 21
    levels: int = 3
    fb_threshold: float = 1.0
    fb_lost: float = 4.0
    drift_tol: float = 3.0
    refind_radius: float = 10.0
    refine_every: int = 1
    refind_levels: int = 1
    mask_margin: float = 2.0
    trust_margin: float | None = None
    neighbours: int = 8
    neighbour_ridge: float = 0.1
    coherence_tol: float | None = 1.5
    coherence_factor: float = 4.0
    own_after: int = 3
    own_margin: float = 0.1
    own_rejoin: int = 5
    own_confidence: float = 0.8
    search_px: float = 10.0
    search_growth: float = 1.0
    search_max: float = 40.0
    search_margin: float = 0.05
    min_ncc: float = 0.8
    sure_ncc: float = 0.9
    jump_ncc: float = 0.5
    update_ncc: float = 0.8
    min_isotropy: float = 0.1
    min_support: float = 0.5
    edge_px: int = 3
    patch_step: int = 2
    normalise_sigma: float = 24.0
    normalise_floor: float = 10.0
    min_group: int = 4
    group_half: float = 8.0
    group_levels: int = 2
    group_ncc: float = 0.7
    group_search_px: float = 24.0
    glare_value: int = 235
    glare_saturation: int = 60
    match_iterations: int = 10
    match_tol: float = 0.05
    max_iter: int = 30
    epsilon: float = 0.01
    memory_mb: float = 128.0

    def __post_init__(self) -> None:
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"Expected an odd window >= 3, got {self.window}")
        if self.levels < 0:
            raise ValueError(f"Expected levels >= 0, got {self.levels}")
        if min(self.fb_threshold, self.drift_tol, self.refind_radius) <= 0:
            raise ValueError("fb_threshold, drift_tol and refind_radius must be positive")
        if self.fb_lost < self.fb_threshold:
            raise ValueError(
                f"fb_lost ({self.fb_lost}) must be at least fb_threshold ({self.fb_threshold})"
            )
        if self.refine_every < 1:
            raise ValueError(f"Expected refine_every >= 1, got {self.refine_every}")
        if self.mask_margin < 0 or (self.trust_margin is not None and self.trust_margin < 0):
            raise ValueError("mask_margin and trust_margin must be non-negative")
        if not -1.0 <= self.jump_ncc < self.update_ncc <= 1.0:
            raise ValueError(
                f"Expected -1 <= jump_ncc < update_ncc <= 1, got {self.jump_ncc} and "
                f"{self.update_ncc}"
            )
        if self.group_half <= 0 or self.group_levels < 0 or self.group_search_px < 0:
            raise ValueError("group_half must be positive, group_levels and group_search_px >= 0")
        if self.own_after < 0 or self.own_rejoin < 1 or not 0 < self.own_confidence <= 1:
            raise ValueError("Expected own_after >= 0, own_rejoin >= 1, 0 < own_confidence <= 1")
        if min(self.search_px, self.search_growth, self.search_max, self.search_margin) < 0:
            raise ValueError("search_px, search_growth, search_max and search_margin must be >= 0")
        if self.normalise_sigma < 0:
            raise ValueError(f"Expected normalise_sigma >= 0, got {self.normalise_sigma}")

    @property
    def lk_params(self) -> dict[str, object]:
        """Keyword arguments of ``cv2.calcOpticalFlowPyrLK``: window, levels, termination."""
        return {
            "winSize": (self.window, self.window),
            "maxLevel": self.levels,
            "criteria": (
                cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                self.max_iter,
                self.epsilon,
            ),
        }

    @property
    def trust_radius(self) -> float:
        """``trust_margin``, or the window side where it is None, pixels."""
        return float(self.window if self.trust_margin is None else self.trust_margin)
