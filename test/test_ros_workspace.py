"""The package as ROS users build and start it: a colcon workspace, and the launch file's plan."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)


def _load_launch_file():
    """launch/inspection.launch.py with launch and launch_ros stood in by recorders (neither is on PyPI)."""
    made = {}

    class Recorder:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]

    mods = {"launch": {"LaunchDescription": type("LaunchDescription", (Recorder,), {})},
            "launch.actions": {"DeclareLaunchArgument": type("DeclareLaunchArgument", (Recorder,), {}),
                               "OpaqueFunction": type("OpaqueFunction", (Recorder,), {})},
            "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
            "launch_ros": {}, "launch_ros.actions": {"Node": type("Node", (Recorder,), {})}}
    saved = {name: sys.modules.get(name) for name in mods}
    try:
        for name, attrs in mods.items():
            mod = types.ModuleType(name)
            mod.__dict__.update(attrs)
            sys.modules[name] = made[name] = mod
        spec = importlib.util.spec_from_file_location("inspection_launch", REPO / "launch" / "inspection.launch.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        for name, old in saved.items():
            if old is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = old


def test_launch_file_starts_the_graphs_nodes_with_its_parameters(tmp_path):
    from wing_inspection.graph import GraphConfig, plan_graph

    launch = _load_launch_file()
    desc = launch.generate_launch_description()
    actions = desc.args[0]
    declared = {a.args[0]: a.kwargs["default_value"] for a in actions if type(a).__name__ == "DeclareLaunchArgument"}
    assert set(declared) == set(launch.ARGUMENTS)
    opaque = next(a for a in actions if type(a).__name__ == "OpaqueFunction")
    context = {**declared, "out": str(tmp_path / "launch"), "drones": "d1,d2", "reference": "/ref.ply"}
    nodes = [n.kwargs for n in opaque.kwargs["function"](context)]
    # the plan `graph --live d1,d2 --no-calibrate` makes
    procs, drones = plan_graph(None, tmp_path / "graph", GraphConfig(live=("d1", "d2"), calibrate=False,
                                                                     reference_path="/ref.ply"))
    assert drones == ["d1", "d2"]
    assert [(n["executable"], n["namespace"]) for n in nodes] == [(p.executable, p.namespace) for p in procs]
    assert ("segmentation_node", "/d2/camera") in [(n["executable"], n["namespace"]) for n in nodes]
    for n, p in zip(nodes, procs):
        assert n["package"] == "wing_inspection" and len(n["parameters"]) == 1
        mine = yaml.safe_load(Path(n["parameters"][0]).read_text())
        theirs = yaml.safe_load(Path(p.params_file).read_text())
        assert list(mine) == ["/**"]   # applies to the node in any namespace
        strip = lambda d: {k: v for k, v in d["/**"]["ros__parameters"].items()  # noqa: E731
                           if not (isinstance(v, str) and str(tmp_path) in v) and k != "upstream_dirs"}
        assert strip(mine) == strip(theirs), n["executable"]
    pose = next(n for n in nodes if n["executable"] == "pose_node")
    params = yaml.safe_load(Path(pose["parameters"][0]).read_text())["/**"]["ros__parameters"]
    assert params["cameras"] == ["d1/camera", "d2/camera"] and params["latched_camera_info"] is False
    assert all("ros_arguments" not in n for n in nodes)
    secured = [n.kwargs for n in opaque.kwargs["function"]({**context, "enclaves": "/wing_inspection"})]
    assert ["--enclave", "/wing_inspection/d1/camera/segmentation_node"] in [n["ros_arguments"] for n in secured]
    assert all(n["ros_arguments"][1].endswith("/" + n["executable"]) for n in secured)
    shared = [n.kwargs for n in opaque.kwargs["function"]({**context, "feature_nodes": "2"})]
    assert [n.get("name", n["executable"]) for n in shared if n["executable"] == "feature_node"] == \
        ["feature_node", "feature_node_1"]
    with pytest.raises(ValueError, match="feature_nodes"):
        opaque.kwargs["function"]({**context, "feature_nodes": "0"})
    inspection = next(n for n in nodes if n["executable"] == "inspection_node")
    assert yaml.safe_load(Path(inspection["parameters"][0]).read_text())["/**"]["ros__parameters"][
        "reference_path"] == "/ref.ply"


@pytest.mark.skipif(shutil.which("colcon", path=str(VENV / "bin")) is None, reason="colcon is installed by make install")
def test_colcon_workspace_builds_both_packages_and_a_node_runs_from_it(tmp_path):
    """`colcon build` in a workspace holding this repository (the wheels' ament as underlay) builds
    wing_inspection_msgs and wing_inspection; a node started from the sourced install finds its share files
    through the ament index and keeps running until SIGINT."""
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    (ws / "src" / "wing_inspection").symlink_to(REPO, target_is_directory=True)
    env = dict(os.environ)
    env.update(AMENT_PREFIX_PATH=str(VENV), CMAKE_PREFIX_PATH=str(VENV), PATH=f"{VENV / 'bin'}:{env.get('PATH', '')}")
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)   # the node must find config/fastdds.xml in its share
    build = subprocess.run([str(VENV / "bin" / "colcon"), "build", "--event-handlers", "console_direct-"],
                           cwd=ws, env=env, capture_output=True, text=True, timeout=1800)
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    assert "2 packages finished" in build.stdout, build.stdout[-2000:]
    install = ws / "install"
    exe = install / "wing_inspection" / "lib" / "wing_inspection" / "pose_node"
    assert exe.is_file() and os.access(exe, os.X_OK)
    share = install / "wing_inspection" / "share" / "wing_inspection"
    assert (share / "config" / "fastdds.xml").is_file() and (share / "launch" / "inspection.launch.py").is_file()
    assert (share / "models" / "segmenter_sim.pt").is_file() and (share / "package.xml").is_file()
    # identified as ament_python (package.xml parsed), so the install is on the ament index
    assert (share / "hook" / "ament_prefix_path.dsv").is_file()
    assert (install / "wing_inspection" / "share" / "ament_index" / "resource_index" / "packages" / "wing_inspection").is_file()
    assert (install / "wing_inspection_msgs" / "share" / "wing_inspection_msgs" / "msg" / "Features.msg").is_file()
    sourced = f"source {install / 'setup.bash'} && "
    where = subprocess.run(["bash", "-c", sourced + f"{sys.executable} -c 'import wing_inspection, wing_inspection_msgs.msg;"
                            "from wing_inspection.paths import share_dir; from wing_inspection.io.typestore import msg_dir;"
                            "print(wing_inspection.__file__); print(share_dir(\"config\")); print(msg_dir())'"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert where.returncode == 0, where.stderr[-3000:]
    module, config, msgs = where.stdout.split()
    assert module.startswith(str(install)) and config == str(share / "config"), where.stdout
    assert msgs.startswith(str(install / "wing_inspection_msgs")), where.stdout
    log = tmp_path / "pose_node.log"
    with open(log, "w") as out:
        node = subprocess.Popen(["bash", "-c", sourced + f"exec {exe} --ros-args -p output_dir:={tmp_path / 'poses'}"],
                                cwd=tmp_path, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "waiting for" not in log.read_text() and node.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(5.0)
        assert node.poll() is None, log.read_text()[-3000:]
        assert "waiting for 6 images" in log.read_text(), log.read_text()[-3000:]
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
        code = node.wait(timeout=60)
    assert code == 0, log.read_text()[-3000:]


def _python312() -> str | None:
    import glob

    found = shutil.which("python3.12")
    cands = ([found] if found else []) + sorted(glob.glob(str(Path.home() / ".pyenv/versions/3.12*/bin/python3.12")))
    for c in cands:
        if subprocess.run([c, "--version"], capture_output=True).returncode == 0:
            return c
    return None


@pytest.mark.skipif(_python312() is None, reason="no Python 3.12 on this machine")
def test_sources_parse_as_python_312_and_import_nothing_it_removed():
    """Jazzy's own Python on Ubuntu 24.04 is 3.12 (the PyPI wheels are 3.11): every source parses with 3.12's
    grammar and imports no module 3.12 removed."""
    script = (
        "import ast, pathlib, sys\n"
        "removed = {'distutils', 'imp', 'asynchat', 'asyncore', 'smtpd'}\n"
        "bad = []\n"
        "for f in sys.argv[1:]:\n"
        "    tree = ast.parse(pathlib.Path(f).read_text(), f)\n"
        "    for n in ast.walk(tree):\n"
        "        names = [a.name for a in n.names] if isinstance(n, ast.Import) else \\\n"
        "            [n.module or ''] if isinstance(n, ast.ImportFrom) else []\n"
        "        bad += [f'{f}: {m}' for m in names if m.split('.')[0] in removed]\n"
        "print(len(sys.argv) - 1); print('\\n'.join(bad))\n")
    files = [str(p) for d in ("wing_inspection", "launch", "test", "tools", "bench") for p in (REPO / d).rglob("*.py")]
    files.append(str(REPO / "ros" / "wing_inspection" / "setup.py"))
    res = subprocess.run([_python312(), "-c", script, *files], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    count, *bad = res.stdout.splitlines()
    assert int(count) == len(files) > 100 and not [b for b in bad if b], bad
