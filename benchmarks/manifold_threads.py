"""Does manifold3d run on more than one core, and does it let other Python threads run?

    python benchmarks/manifold_threads.py

1. CPU time against wall time of a Boolean and of the ``Manifold(Mesh64)`` constructor (two spheres
   of 180 k triangles): equal means one thread.
2. A pure-Python counter thread runs while the main thread calls manifold3d; its rate against its
   rate alone (the main thread sleeping) says how much of the call released the GIL (100 %: all of
   it, on a free core; a loaded machine lowers every figure alike). Medians of three.
docs/tpms.md ("The Boolean in a worker thread").
"""

from __future__ import annotations

import resource
import statistics
import threading
import time

import manifold3d as m3d
import numpy as np


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    a = m3d.Manifold.sphere(1.0, 600)
    b = m3d.Manifold.sphere(1.0, 600).translate((0.5, 0.0, 0.0))
    a.status(), b.status()
    mesh = a.to_mesh64()
    V, F = np.asarray(mesh.vert_properties).copy(), np.asarray(mesh.tri_verts).copy()

    def boolean():
        (a - b).status()

    def ctor():
        m3d.Manifold(m3d.Mesh64(vert_properties=V, tri_verts=F)).status()

    def ctx():
        m3d.ExecutionContext().from_mesh(m3d.Mesh64(vert_properties=V, tri_verts=F)).status()

    for name, fn in (("a - b, status()", boolean), ("Manifold(Mesh64)", ctor)):
        t, c = time.perf_counter(), _cpu()
        fn()
        print(f"{name}: wall {time.perf_counter() - t:.3f} s, CPU {_cpu() - c:.3f} s")
    count, stop = [0], [False]

    def spin():
        while not stop[0]:
            count[0] += 1

    th = threading.Thread(target=spin)
    th.start()

    def rate(fn):
        c0, t0 = count[0], time.perf_counter()
        fn()
        return (count[0] - c0) / (time.perf_counter() - t0)

    rates = {name: statistics.median(rate(fn) for _ in range(3))
             for name, fn in (("alone", lambda: time.sleep(0.3)), ("a - b, status()", boolean),
                              ("Manifold(Mesh64)", ctor), ("ExecutionContext.from_mesh", ctx))}
    stop[0] = True
    th.join()
    for name, r in rates.items():
        print(f"counter thread during {name}: {100 * r / rates['alone']:.0f} % of its rate alone")
    print(f"{len(F):,} triangles per sphere")


if __name__ == "__main__":
    main()
