"""The wound bed's seen share on an NBV recording as ``surfcli measure`` computes it, for the
NBV loop's completeness (``run_nbv(..., bed_check=bed_check)``): one rule for both."""

from __future__ import annotations

import numpy as np

from surfcli.errors import NoAnswerError


def bed_check(recordings, voxel_m: float, depth_scale: float, min_seen: float,
              sensor=None):
    """The wound bed's and rim's seen shares on the fused model, as ``surfcli measure``
    computes them on the run's ``nbv/final.ply`` (its defaults, no ``--input``): the
    recordings ``(frame, base_T_cam, empty)`` fused as the final cloud, its colours
    re-registered from the views as the run stores them (``colour_reg.register_views`` on
    ``frames.stored_frame``: depth quantised to ``depth_scale``, colour through JPEG), the
    rim by colour (``measure.wound.wound_bed``, ``MeasureConfig()``). Returns (figures,
    ``WoundBed`` or None when no rim is found; then ``missing`` says so). ``sensor``: the
    model that bounds the final cloud's mixed-pixel filter (``nbv.loop.recording_points``)."""
    from surfcli.measure.colour_reg import View, register_views
    from surfcli.measure.wound import MeasureConfig, wound_bed
    from surfcli.nbv.loop import fuse_recordings
    from surfcli.runs.frames import stored_frame

    mc = MeasureConfig()
    cloud = fuse_recordings(recordings, voxel_m, sensor=sensor)
    out = {"threshold": min_seen, "seen_share": None, "rim_seen_share": None}
    if len(cloud.points) == 0:
        return {**out, "missing": ["nothing was recorded"]}, None
    views = []
    for frame, T, _ in recordings:
        f = stored_frame(frame, depth_scale)
        views.append(View(f.depth_m, f.color, f.K, np.asarray(T, float)))
    colors, reg = register_views(cloud.points, cloud.colors, views, voxel_m, mc.seed)
    out["colour_offset_px"] = list(reg.offset_px)
    try:
        bed = wound_bed(cloud.points, colors, config=mc)
    except NoAnswerError as exc:
        return {**out, "missing": [f"the wound could not be measured on the fused model "
                                   f"({exc.message})"]}, None
    return {**out, "seen_share": round(bed.seen_share, 4),
            "rim_seen_share": round(bed.rim_seen_share, 4),
            "missing": bed.missing(min_seen)}, bed
