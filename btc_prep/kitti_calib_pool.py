"""Numbers measured on the real KITTI sample (`../shared/kitti_sample`, 13 training frames) for `btc-prep synth`.

The synthetic KITTI scenes (btc_prep.synth.KittiRig) take their calibration, ground plane and LiDAR rings from
here, so they need no KITTI files at run time. `benchmarks/bench_sim2real.py --stats` re-measures every number
from the sample; docs/synth.md tabulates them beside the synthetic values.
"""

from __future__ import annotations

from dataclasses import dataclass

from .kitti import Calib, calib_from_values


@dataclass(frozen=True)
class KittiCalibEntry:
    """One distinct calibration of the sample (P2, R0_rect, Tr_velo_to_cam exactly as its calib files give them)
    and the sample frames whose calib/NNNNNN.txt holds it."""

    frames: tuple[str, ...]
    P2: tuple[tuple[float, ...], ...]
    R0_rect: tuple[tuple[float, ...], ...]
    Tr_velo_to_cam: tuple[tuple[float, ...], ...]

    def calib(self) -> Calib:
        return calib_from_values(__file__, {"P2": self.P2, "R0_rect": self.R0_rect,
                                            "Tr_velo_to_cam": self.Tr_velo_to_cam}, frame=self.frames[0])


# The sample's 13 calib files hold three distinct calibrations (three recording days).
KITTI_CALIB_POOL = (
    KittiCalibEntry(
        frames=("000000",),
        P2=((707.0493, 0.0, 604.0814, 45.75831), (0.0, 707.0493, 180.5066, -0.3454157), (0.0, 0.0, 1.0, 0.004981016)),
        R0_rect=((0.9999128, 0.01009263, -0.008511932), (-0.01012729, 0.9999406, -0.004037671),
                 (0.008470675, 0.004123522, 0.9999556)),
        Tr_velo_to_cam=((0.006927964, -0.9999722, -0.002757829, -0.02457729),
                        (-0.001162982, 0.002749836, -0.9999955, -0.06127237),
                        (0.9999753, 0.006931141, -0.001143899, -0.3321029))),
    # The 2011_09_26 drives: the calibration every synthetic frame used before the pool (LevelRig still does).
    KittiCalibEntry(
        frames=("000001", "000002", "000003", "000004", "000005", "000007", "000008", "000009", "000142", "000217"),
        P2=((721.5377, 0.0, 609.5593, 44.85728), (0.0, 721.5377, 172.854, 0.2163791), (0.0, 0.0, 1.0, 0.002745884)),
        R0_rect=((0.9999239, 0.00983776, -0.007445048), (-0.009869795, 0.9999421, -0.004278459),
                 (0.007402527, 0.004351614, 0.9999631)),
        Tr_velo_to_cam=((0.007533745, -0.9999714, -0.000616602, -0.004069766),
                        (0.01480249, 0.0007280733, -0.9998902, -0.07631618),
                        (0.9998621, 0.00752379, 0.01480755, -0.2717806))),
    KittiCalibEntry(
        frames=("000006", "000076"),
        P2=((718.3351, 0.0, 600.3891, 44.50382), (0.0, 718.3351, 181.5122, -0.5951107), (0.0, 0.0, 1.0, 0.002616315)),
        R0_rect=((0.9999478, 0.009791707, -0.002925305), (-0.009806939, 0.9999382, -0.005238719),
                 (0.002873828, 0.005267134, 0.999982)),
        Tr_velo_to_cam=((0.007755449, -0.9999694, -0.001014303, -0.007275538),
                        (0.002294056, 0.001032122, -0.9999968, -0.06324057),
                        (0.9999673, 0.007753097, 0.00230199, -0.2670414))),
)
LEVEL_RIG_ENTRY = 1  # the 2011_09_26 entry

# The ground as KITTI's labels see it: least-squares fit of the label bottoms' rectified-camera y against z,
# y = a + b z, over all 58 non-DontCare objects of the sample (z 3.7-69.4 m; residual RMS 0.29 m, standard
# errors 0.067 m and 0.0021). Camera y points down, so a is the camera's height above that ground.
KITTI_GROUND_LINE = (1.5368, 0.00328)

# Elevation (deg, top ring first) of the 64 rings: per scan, a ring is a run of points whose azimuth rises
# (each ring starts and ends facing forward), its elevation the median of atan2(z, hypot(x, y)); the value
# is the median over the 13 scans (per-ring spread across scans: median 0.67 deg).
KITTI_RING_ELEVATIONS_DEG = (
    2.599, 2.229, 1.959, 1.52, 1.232, 0.814, 0.546, 0.16, -0.152, -0.55, -0.835, -1.188, -1.569, -1.891,
    -2.206, -2.503, -2.802, -3.161, -3.438, -3.817, -4.126, -4.461, -4.79, -5.124, -5.497, -5.842, -6.117,
    -6.424, -6.802, -7.136, -7.357, -7.694, -8.31, -8.842, -9.28, -9.685, -10.145, -10.739, -11.245, -11.679,
    -12.119, -12.545, -13.081, -13.599, -14.178, -14.614, -15.124, -15.491, -16.106, -16.63, -17.185, -17.64,
    -18.134, -18.54, -18.983, -19.534, -20.046, -20.643, -21.133, -21.536, -21.974, -22.616, -23.136, -23.614,
)
