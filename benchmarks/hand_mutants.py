"""Hand mutants of the certificate's reporting code (issue 23, item 6; a benchmark, not a test).

cosmic-ray covers ``apf_envs/certificate.py`` and ``apf_envs/braking.py`` (docs/limits.md); the
code that turns them into ``info["certificate"]`` lives in large modules (``envs/core.py``'s
``_info``, ``_govern`` and ``_plant_info``, ``integrate.py``'s holding brake), where a full
mutation run would be thousands of mutants. ``MUTANTS`` is one textual mutant per premise,
dropped or loosened; each is applied to a copy of the repository (``--root``, a git worktree:
``git worktree add /tmp/mut HEAD``), the certificate tests run with ``-x``, and the copy
restored. Prints one row per mutant (killed, and by which test) and writes ``--json``.

``python benchmarks/hand_mutants.py --root /tmp/mut`` (about 10 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

TESTS = ("tests/test_certificate_premises.py", "tests/test_certificate.py", "tests/test_braking.py",
         "tests/test_braking_disturbance.py", "tests/test_limits.py", "tests/test_robust.py",
         "tests/test_sampled_data.py", "tests/test_integrate.py")

CORE, INTEGRATE, GOVERNOR = "apf_envs/envs/core.py", "apf_envs/integrate.py", "apf_envs/kernel/governor.py"
MUTANTS = [  # (file, original, mutant, what it breaks)
    (CORE, "failed |= np.where((pair >= 0) & (joint >= 0), 0, cert.IN_SET)",
     "failed |= np.where((pair >= 0) | (joint >= 0), 0, cert.IN_SET)", "braking in_set: either margin"),
    (CORE, "failed |= np.where((pair >= 0) & (joint >= 0), 0, cert.IN_SET)",
     "failed |= np.where((pair >= -1e-3) & (joint >= 0), 0, cert.IN_SET)", "braking in_set: 1 mm slack"),
    (CORE, "failed |= np.where((braked[:, None] & saturated) | (demand[:, None] > 1.0), cert.TORQUE, 0)",
     "failed |= np.where(demand[:, None] > 1.0, cert.TORQUE, 0)", "braked-brake saturation ignored"),
    (CORE, "failed |= np.where((braked[:, None] & saturated) | (demand[:, None] > 1.0), cert.TORQUE, 0)",
     "failed |= np.where(braked[:, None] & saturated, cert.TORQUE, 0)", "blended brake's demand ignored"),
    (CORE, "failed |= np.where(out[..., K.HOLDS] > 0.5, 0, cert.IN_SET)", "failed |= 0", "energy in_set ignored"),
    (CORE, "            failed |= np.where(saturated, cert.TORQUE, 0)", "            failed |= 0",
     "energy torque premise ignored"),
    (CORE, "failed |= np.where(step.unguarded[:, None], cert.PERIOD, 0)", "failed |= 0", "unguarded period ignored"),
    (CORE, "        failed |= np.where(contact, cert.AUDIT, 0)", "        failed |= 0", "audit premise ignored"),
    (CORE, "contact = (out[..., K.EXACT] <= 0) if c.exact_audit",
     "contact = (out[..., K.EXACT] < -1e-3) if c.exact_audit", "audit 1 mm slack"),
    (CORE, "            contact = contact | (lims[\"joint_limit_clearance\"] <= 0)", "            contact = contact",
     "audit ignores joints"),
    (CORE, "failed |= np.where(peak <= c.disturbance.bound, 0, cert.DISTURBANCE)[:, None]", "failed |= 0",
     "disturbance premise ignored"),
    (CORE, "            failed |= cert.MODEL", "            failed |= 0", "model premise ignored"),
    (CORE, "np.where(cert.mount_guard(scene) > 0, 0, cert.GUARDED)",
     "np.where(cert.mount_guard(scene) > -1, 0, cert.GUARDED)", "mount guard premise slack"),
    (CORE, "braked = mask & (~np.all((pair >= 0) & (joint >= 0), axis=1) | step.failed)",
     "braked = mask & ~np.all((pair >= 0) & (joint >= 0), axis=1)", "governor ignores failed periods"),
    (CORE, "braked = mask & (~np.all((pair >= 0) & (joint >= 0), axis=1) | step.failed)",
     "braked = mask & (~np.all((pair >= 0), axis=1) | step.failed)", "governor ignores joint margins"),
    (CORE, "            sim.restore(start, braked)\n", "", "brake from the policy's end"),
    (GOVERNOR, "    gv[GV_LAMBDA] = min(h, 1.0) if finite and h > 0.0 else 0.0",
     "    gv[GV_LAMBDA] = min(h, 1.0) if finite and h > 0.0 else 0.2", "blend never wholly the brake"),
    (GOVERNOR, "    gv[GV_LAMBDA] = min(h, 1.0) if finite and h > 0.0 else 0.0",
     "    gv[GV_LAMBDA] = min(h + 1.0, 1.0) if finite and h > -1.0 else 0.0", "blend one width late"),
    (GOVERNOR, "        v = (clear[i] - gov[G_MARGIN] - gov[G_ALPHA + i] * s) / gov[G_BLEND]",
     "        v = (clear[i] - gov[G_MARGIN] - gov[G_ALPHA + i] * 0.5 * s) / gov[G_BLEND]", "blend halves S(KE)"),
    (GOVERNOR, "        if low >= clear[ia] and (io < 0 or low >= clear[io]):",
     "        if low >= 0.0 and (io < 0 or low >= 0.0):", "clearance skips near pairs"),
    ("apf_envs/kernel/evaluation.py", "                brake = work.lim[0, j] + gv[GV_BRAKE + j]",
     "                brake = work.lim[0, j] + work.tau[j] + gv[GV_BRAKE + j]", "brake keeps the shield's torque"),
    (INTEGRATE, "        self._y[envs] = Y[envs]\n        self._report(envs)\n",
     "        self._y[envs] = Y[envs]\n        self._buf[envs, kernel.H_VALID] = 0.0\n",
     "restore keeps the old report"),
    (CORE, "info[\"certificate_holds\"] = info[\"certificate\"] == cert.CERTIFIED",
     "info[\"certificate_holds\"] = info[\"certificate\"] != cert.VOID", "holds when none"),
    (INTEGRATE, "            stop = run & (np.sqrt(2.0 * np.maximum(self.kinetic, 0.0)) <= hold)",
     "            stop = run & (np.sqrt(2.0 * np.maximum(self.kinetic, 0.0)) <= 10 * hold)", "hold engages 10x fast"),
    (INTEGRATE, "        held = envs & np.all(self._y[:, nq:2 * nq] == 0.0, axis=1) if hold is not None",
     "        held = envs & np.all(self._y[:, nq:2 * nq] == 0.0, axis=1) if False", "no hold from rest"),
    ("apf_envs/certificate.py", "    return np.where(np.asarray(failed) == 0, CERTIFIED, VOID).astype(np.int64)",
     "    return np.where(np.asarray(failed) <= 1, CERTIFIED, VOID).astype(np.int64)", "in_set bit ignored"),
]


def run(root: str, tests=TESTS) -> list[dict]:
    rows = []
    for path, old, new, what in MUTANTS:
        p = os.path.join(root, path)
        with open(p) as f:
            src = f.read()
        if src.count(old) != 1:
            rows.append(dict(file=path, what=what, result=f"original found {src.count(old)} times, not once"))
            print(rows[-1], flush=True)
            continue
        with open(p, "w") as f:
            f.write(src.replace(old, new))
        try:
            env = dict(os.environ, APF_ENVS_FAST_TESTS="1", SDL_VIDEODRIVER="dummy", MPLBACKEND="Agg")
            r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests], cwd=root,
                               capture_output=True, text=True, timeout=1800, env=env)
            by = [line.split("::", 1)[1].split(" ")[0] for line in r.stdout.splitlines() if line.startswith("FAILED")]
            rows.append(dict(file=path, what=what, result="killed" if r.returncode else "survived", by=by[:1]))
        finally:
            with open(p, "w") as f:
                f.write(src)
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, help="a copy of the repository to mutate (a git worktree)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if os.path.realpath(args.root) == os.path.realpath(os.path.join(os.path.dirname(__file__), "..")):
        p.error("--root must be a copy of the repository (git worktree add /tmp/mut HEAD), not this checkout")
    rows = run(args.root)
    killed = sum(r["result"] == "killed" for r in rows)
    print(f"{killed} of {len(rows)} killed")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
