"""Measure the bridge: CPU per vehicle and the setpoint rate seen at the vehicles.

    /tmp/venv/bin/python tests/adapters/measure_bridge.py N
"""
import sys, time, zenoh, tempfile, re, os
from pathlib import Path
sys.path.insert(0, "/work/main")
from guidance.zenoh_session import free_tcp_port, router_config
from tests.adapters.stack import Stack
n = int(sys.argv[1])
ep = f"tcp/127.0.0.1:{free_tcp_port()}"
with zenoh.open(router_config([ep])):
    st = Stack(Path(tempfile.mkdtemp()), ep, n, extra="[bridge]\nend_action = \"hold\"\ntakeoff_timeout_s = 60\n")
    st.publishing.set()
    ok = st.wait_phase("flying", 90)
    print("all flying", ok, round(time.monotonic() - st.t0, 1), "s")
    for i in st.ids: st.cmd[i] = (0.3, 0.1)
    pid = st.bridge.pid
    def cpu():
        f = open(f"/proc/{pid}/stat").read().split(")")[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    c0, n0, t0 = cpu(), st.sim.stats["setpoints"], time.monotonic()
    time.sleep(10)
    c1, n1, t1 = cpu(), st.sim.stats["setpoints"], time.monotonic()
    dt = t1 - t0
    print(f"N={n}: bridge CPU {100*(c1-c0)/dt:.1f}% of a core, {100*(c1-c0)/dt/n:.2f}% per vehicle; "
          f"setpoints at the vehicles {(n1-n0)/dt/n:.1f} Hz per vehicle; sim rtf {st.sim.rtf():.2f}")
    st.close()
    m = re.findall(r"metrics: (.*)", st.bridge.log_text())
    print("bridge final metrics:", m[-1][:400] if m else None)
