"""The declared dataflow: ``trepang graph --check`` on the installed services and on
specs built here, the README block it generates, and the bus holding a service to
its declaration (real Zenoh sessions on loopback)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from shared import graph
from shared import schemas as s
from shared import topics as t
from shared.bus import InputQueue, LatestValue, UndeclaredTopic
from shared.registry import ExternalSource, Input, ServiceSpec, discover
from tests.helpers import wait_until

REPO = graph.REPO
CONTROL_PLANE = "services.control_plane.service"   # real code for the specs built here


def errors(problems):
    return [p.message for p in problems if p.level == "error"]


def test_trepang_graph_check_passes_on_the_installed_services():
    result = subprocess.run([sys.executable, "-m", "shared.cli", "graph", "--check"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr + result.stdout
    assert f"dataflow of {len(discover())} services: 0 error(s)" in result.stdout


def test_an_input_nobody_produces_fails_the_check():
    # no gaze tracker, and so no gaze tasking (it needs the tracker's fixations)
    installed = [spec for spec in discover().values()
                 if "gaze/sample" not in spec.outputs and spec.name != "gaze_tasking"]
    orphan = ServiceSpec("gaze_reader", CONTROL_PLANE, "reads gaze", inputs=(Input("gaze/sample"),))
    found = errors(graph.check([*installed, orphan]))
    assert any("gaze_reader: input 'gaze/sample' has no producer" in m for m in found), found
    # declared optional it is only noted; an external source that publishes it satisfies it
    optional = ServiceSpec("gaze_reader", CONTROL_PLANE, "x", inputs=(Input("gaze/sample", optional=True),))
    assert not any("has no producer" in m for m in errors(graph.check([*installed, optional])))
    tracker = ExternalSource("eye tracker", "a Tobii on the pilot's screen", ("gaze/sample",))
    assert not any("has no producer" in m for m in errors(graph.check([*installed, orphan], [tracker])))


def test_a_declared_output_never_published_fails_the_check():
    spec = discover()["control_plane"]
    boasting = ServiceSpec(spec.name, spec.module, spec.description, inputs=spec.inputs,
                           outputs=(*spec.outputs, "gaze/target"), calls=spec.calls)
    found = errors(graph.check([*(v for k, v in discover().items() if k != spec.name), boasting]))
    assert any("declared output 'gaze/target' is never published" in m for m in found), found


def test_code_that_uses_an_undeclared_topic_fails_the_check():
    spec = discover()["control_plane"]
    silent = ServiceSpec(spec.name, spec.module, spec.description, inputs=spec.inputs, outputs=("control/mode",),
                         calls=spec.calls)
    found = errors(graph.check([*(v for k, v in discover().items() if k != spec.name), silent]))
    assert any("uses topic 'cmd/pilot', which its ServiceSpec does not declare" in m for m in found), found
    # the scan follows the service's own imports: recording_routes.py calls recorder/control
    use = graph.scan_service_code(spec)
    assert "recorder/control" in use.topics and "recording_routes.py" in use.topics["recorder/control"]


def test_wrong_names_and_kinds_and_missing_servers_fail_the_check():
    spec = ServiceSpec("confused", CONTROL_PLANE, "x", inputs=(Input("vehicle/request"), Input("no/such")),
                       calls=("cmd/pilot",))
    found = errors(graph.check([spec]))
    assert any("input 'vehicle/request' is a query topic" in m for m in found), found
    assert any("input 'no/such' is not a topic" in m for m in found), found
    assert any("called query 'cmd/pilot' is a json topic" in m for m in found), found
    lonely = ServiceSpec("lonely", CONTROL_PLANE, "x", calls=("vehicle/request",))
    assert any("calls 'vehicle/request', which no service serves" in m for m in errors(graph.check([lonely])))


def test_a_bad_input_policy_is_refused_where_it_is_declared():
    with pytest.raises(ValueError, match="policy 'block'"):
        Input("cmd/pilot", "block")
    with pytest.raises(ValueError, match="queue"):
        Input("cmd/pilot", "drop_oldest", queue=0)


def test_the_readme_block_is_the_generated_text():
    specs = list(discover().values())
    text = graph.render_text(specs)
    readme = (REPO / "README.md").read_text()
    assert graph.readme_block(text) in readme, "README's dataflow is stale: run `trepang graph --docs`"
    for spec in specs:
        assert spec.name in text


def test_the_picture_is_drawn(tmp_path):
    out = graph.draw(list(discover().values()), tmp_path / "flow.svg")
    svg = out.read_text()
    assert "<svg" in svg and "camera/forward" in svg and "vehicle_gateway" in svg


def test_a_services_bus_is_held_to_its_declaration(make_bus):
    spec = ServiceSpec("held", CONTROL_PLANE, "x",
                       inputs=(Input("vehicle/telemetry", timeout_s=0.5), Input("cmd/pilot", "drop_oldest", queue=3),
                               Input("vehicle/event", "callback")),
                       outputs=("cmd/pilot",))
    bus = make_bus("held", dataflow=spec)
    bus.publisher(t.CMD_PILOT)
    bus.publisher(t.STATS, "held", bus.instance)           # the runtime's outputs need no declaration
    assert bus.undeclared() == {}
    bus.publisher(t.CMD_SERVO)                              # not declared: logged and counted, still works
    bus.latest(t.MODE)
    assert bus.undeclared() == {"publish cmd/servo": 1, "subscribe control/mode": 1}
    strict = make_bus("held", dataflow=spec, strict=True)
    with pytest.raises(UndeclaredTopic, match="cmd/servo"):
        strict.publisher(t.CMD_SERVO)
    with pytest.raises(UndeclaredTopic, match="vehicle/request"):
        strict.request(t.VEHICLE_REQUEST, s.VehicleRequest(action="arm"), timeout_s=0.2)


def test_bus_input_builds_the_declared_reader(make_bus):
    spec = ServiceSpec("reader", CONTROL_PLANE, "x",
                       inputs=(Input("vehicle/telemetry", timeout_s=0.5), Input("cmd/pilot", "drop_oldest", queue=3),
                               Input("vehicle/event", "callback")))
    bus = make_bus("reader", dataflow=spec, strict=True)
    telemetry = bus.input(t.TELEMETRY)
    pilot = bus.input(t.CMD_PILOT)
    events: list = []
    bus.input(t.VEHICLE_EVENT, events.append)
    assert isinstance(telemetry, LatestValue) and telemetry.timeout_s == 0.5
    assert isinstance(pilot, InputQueue) and (pilot.maxlen, pilot.policy) == (3, "drop_oldest")
    with pytest.raises(UndeclaredTopic):
        bus.input(t.MODE)
    with pytest.raises(TypeError, match="callback"):
        bus.input(t.TELEMETRY, events.append)

    sender = make_bus("sender")
    send = sender.publisher(t.CMD_PILOT)
    wait_until(lambda: (send.put(s.Command(surge=0.1)), len(pilot) > 0)[1], message="the queue to fill")
    for k in range(6):
        send.put(s.Command(surge=0.1 * (k % 5)))
    wait_until(lambda: pilot.overflow > 0, message="the declared bound to drop the oldest")
    assert len(pilot) <= 3
    sender.publish(t.TELEMETRY, s.Telemetry(link=s.LinkState.up))
    assert wait_until(lambda: telemetry.fresh(), message="telemetry within its declared timeout").link == s.LinkState.up


def test_health_reads_and_watches_go_together():
    spec = discover()["control_plane"]
    blind = ServiceSpec(spec.name, spec.module, spec.description, inputs=spec.inputs, outputs=spec.outputs,
                        calls=spec.calls)
    others = [v for k, v in discover().items() if k != spec.name]
    assert any("reads health tokens without declaring watches" in m for m in errors(graph.check([*others, blind])))
    gateway = discover()["vehicle_gateway"]
    nosy = ServiceSpec(gateway.name, gateway.module, gateway.description, inputs=gateway.inputs,
                       outputs=gateway.outputs, serves=gateway.serves, watches=("*",))
    others = [v for k, v in discover().items() if k != gateway.name]
    assert any("declares watches=('*',) but never calls bus.alive" in m for m in errors(graph.check([*others, nosy])))


def test_a_health_read_the_spec_does_not_declare_is_held_at_run_time(make_bus):
    spec = ServiceSpec("watcher", CONTROL_PLANE, "x", watches=("detector",))
    bus = make_bus("watcher", dataflow=spec)
    bus.alive("detector", timeout_s=0.1)
    assert bus.undeclared() == {}
    bus.alive(timeout_s=0.1)
    assert bus.undeclared() == {"watch the health of *": 1}
    with pytest.raises(UndeclaredTopic, match="watches"):
        make_bus("watcher", dataflow=spec, strict=True).watch_health(lambda *_: None, service="recorder")
