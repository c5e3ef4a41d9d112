"""Issue 29's KLT-bias hypothesis, tested against an independent matcher and the ground-truth motion.

    PYTHONPATH=src python bench/diagnostics/vo_klt_bias.py [07_160] [short_frames=2] [klt_window=11] [klt_levels=3]

SIFT matches (ratio 0.7) between frames i and i+short are the reference; the same SIFT keypoints of frame
i are tracked frame by frame with pyramidal KLT (plain, and started at the ground-truth rotation's
homography K R K^-1 as the VO's prediction does for tracks without a landmark). Printed per class (turn:
more than 1 deg/frame of ground-truth rotation; straight): the median difference KLT - SIFT along the
flow the translation causes (SIFT pixel minus the birth pixel rotated by the ground truth), as % of that
flow and in px. A KLT that underestimates the shift in turns shows a negative % there only.

Measured (KITTI 07_160, short=2, window 11, 3 levels): turn -0.20 % (plain) / -0.18 % (guess), straight
-0.19 % / -0.19 %; turn_51: turn -0.45 % / -0.45 %, straight +0.07 %: no turn-specific bias, far from the
~3 % that would explain the depth excess.
"""
import sys

import cv2
import numpy as np

sys.path[:0] = [str(__import__("pathlib").Path(__file__).resolve().parents[1] / d) for d in ("suites", ".")]
import vo_kitti as vk

from mapfuse.core import transforms as tf
from mapfuse.io import read_trajectory
from mapfuse.vo.images import iter_images, load_calibration

args = sys.argv[1:] + ["07_160", "2", "11", "3"][len(sys.argv) - 1:]
name, short, win, lev = args[0], int(args[1]), int(args[2]), int(args[3])
folder, images, poses = vk.SEQUENCES[name]
d = vk.DATA / folder
calib = load_calibration(d / "calib.txt"); K = calib.left.K.copy()
frames = [f[1] if f[1].ndim == 2 else cv2.cvtColor(f[1], cv2.COLOR_BGR2GRAY) for f in iter_images(d / images)]
gt = read_trajectory(d / poses, "kitti")
Tcw = [tf.invert(P) for P in gt.poses]
sift = cv2.SIFT_create(4000)
bf = cv2.BFMatcher()
crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
def yaw(i, j):
    R = Tcw[j][:3,:3] @ Tcw[i][:3,:3].T
    return np.degrees(np.arccos(np.clip((np.trace(R)-1)/2, -1, 1)))
out = {"turn": {"plain": [], "guess": []}, "straight": {"plain": [], "guess": []}}
for i in range(0, len(frames) - short, 2):
    j = i + short
    ka, da = sift.detectAndCompute(frames[i], None); kb, db = sift.detectAndCompute(frames[j], None)
    m = [x[0] for x in bf.knnMatch(da, db, k=2) if len(x) == 2 and x[0].distance < 0.7 * x[1].distance]
    a = np.array([ka[x.queryIdx].pt for x in m], np.float32); b = np.array([kb[x.trainIdx].pt for x in m], np.float32)
    R = Tcw[j][:3,:3] @ Tcw[i][:3,:3].T
    H = K @ R @ np.linalg.inv(K)
    rot = cv2.perspectiveTransform(a.reshape(-1,1,2), H).reshape(-1,2)
    trans = b - rot; n = np.linalg.norm(trans, axis=1)
    x = (a - K[:2, 2]) / np.diag(K)[:2]
    lab = "turn" if yaw(i, j) / short > 1.0 else "straight"
    for mode in ("plain", "guess"):
        p = a.reshape(-1,1,2).copy(); okall = np.ones(len(a), bool)
        for f in range(i, j):
            if mode == "guess":
                Rf = Tcw[f+1][:3,:3] @ Tcw[f][:3,:3].T
                g = cv2.perspectiveTransform(p, K @ Rf @ np.linalg.inv(K)).astype(np.float32)
                p, st, _ = cv2.calcOpticalFlowPyrLK(frames[f], frames[f+1], p, g.copy(), winSize=(win, win), maxLevel=lev, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            else:
                p, st, _ = cv2.calcOpticalFlowPyrLK(frames[f], frames[f+1], p, None, winSize=(win, win), maxLevel=lev, criteria=crit)
            okall &= st.ravel() == 1
        q = p.reshape(-1, 2)
        diff = q - b
        ok = okall & (np.linalg.norm(diff, axis=1) < 1.5) & (n > 2) & (np.hypot(x[:,0], x[:,1]) < np.tan(np.radians(30)))
        if ok.sum() < 20: continue
        along = np.sum(diff[ok] * trans[ok], axis=1) / n[ok]
        out[lab][mode].append((np.median(along / n[ok]), np.median(along)))
for lab, v in out.items():
    for mode, r in v.items():
        if r:
            r = np.array(r); print(lab, mode, len(r), "KLT-SIFT along trans flow: rel %", round(100*float(np.median(r[:,0])), 2), "px", round(float(np.median(r[:,1])), 3))
