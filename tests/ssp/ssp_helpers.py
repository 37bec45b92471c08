"""Constants and helpers of the SSP tests: the exported parking file, and edits of it."""

import io
import zipfile

from cosim.ssp import NAMESPACES, build_ssp_master, read_ssp

STOP = 1.0
STEP = 1e-4
RECORD = ["plant.tau_s", "driver.theta_ref"]
SSD = "{%s}" % NAMESPACES["ssd"]
SSC = "{%s}" % NAMESPACES["ssc"]
SSV = "{%s}" % NAMESPACES["ssv"]
OSP = "{%s}" % NAMESPACES["osp"]


def _jacobi(parking_ssp, time_grid_ns=None, record=RECORD, step_size=STEP):
    """Our master on the SSP file with Jacobi coupling, optionally on libcosim's nanosecond time grid."""
    system = read_ssp(parking_ssp)
    master = build_ssp_master(system, algorithm="jacobi")
    if time_grid_ns is not None:
        # Hand every FMU libcosim's times: t_k = k*h_ns/1e9 and h = t_(k+1) - t_k.
        for component in master.components.values():
            def bind(inner=component.bind_step):
                step = inner()

                def on_grid(t, h):
                    k = round(t / step_size)
                    t0, t1 = k * time_grid_ns / 1e9, (k + 1) * time_grid_ns / 1e9
                    return step(t0, t1 - t0)
                return on_grid
            component.bind_step = bind  # the master then calls it (Component.stage)
    return master.run(system.stop_time, system.step, record=record)


def _edit(ssp, out, edit=None, drop=(), fmu_edit=None):
    """A copy of ``ssp`` with its .ssd text edited, members dropped, or the Driver FMU's files edited."""
    with zipfile.ZipFile(ssp) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            if info.filename in drop:
                continue
            data = src.read(info)
            if info.filename == "SystemStructure.ssd" and edit is not None:
                data = edit(data.decode()).encode()
            if info.filename == "resources/Driver.fmu" and fmu_edit is not None:
                fmu, buffer = zipfile.ZipFile(io.BytesIO(data)), io.BytesIO()
                module = fmu.read("resources/slavemodule.txt").decode().strip()
                with zipfile.ZipFile(buffer, "w") as new:
                    for member in fmu.infolist():
                        content = fmu_edit(member.filename, fmu.read(member), module)
                        if content is not None:
                            new.writestr(member, content)
                data = buffer.getvalue()
            dst.writestr(info, data)
    return out
