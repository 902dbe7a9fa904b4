"""The viewer end to end: headless PNG from a live publisher, rendering, CLI options, keygen."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from carslam.cli import main
from carslam.sensor.types import LaserScan
from carslam.transport import curve
from carslam.transport.client import StreamClient
from carslam.transport.publisher import StreamPublisher
from carslam.viewer.render import UNKNOWN_GREY, MapView, map_image, render_png
from tests.transport.conftest import grid_of, make_config, wait_for

pytest.importorskip("matplotlib")


def _room() -> np.ndarray:
    grid = np.full((80, 100), -1, np.int8)
    grid[5:75, 5:95] = 0
    grid[5, 5:95] = grid[74, 5:95] = 100
    grid[5:75, 5] = grid[5:75, 94] = 100
    return grid


def _scan() -> LaserScan:
    n = 90
    return LaserScan(
        t_s=0.0,
        ranges_m=np.full(n, 1.5),
        status=np.zeros(n, np.uint8),
        angle_min_rad=0.0,
        angle_increment_rad=2 * np.pi / n,
    )


def test_map_image_levels() -> None:
    img = map_image(np.array([[-1, 0, 100, 50]], np.int8))
    np.testing.assert_allclose(img, [[UNKNOWN_GREY, 1.0, 0.0, 0.5]])


@pytest.mark.slow
def test_headless_viewer_writes_png_of_live_stream(ctx, server_factory, tmp_path) -> None:
    config = make_config(teleop_enabled=False)
    pub = StreamPublisher(ctx, config)
    srv = server_factory(config, pub.map_snapshot)
    grid = _room()
    pub.publish_map(grid, (-2.5, -2.0), 0.05)  # before the viewer starts: via snapshot
    stop = threading.Event()

    def drive() -> None:
        t = 0.0
        while not stop.is_set():
            t += 0.02
            pub.publish_pose(t, 0.5 * np.cos(t), 0.5 * np.sin(t), t + np.pi / 2)
            pub.publish_scan(_scan(), (0.0, 0.0, 0.0))
            pub.publish_diag({"slam": {"neff": 17.0}})
            time.sleep(0.02)

    thread = threading.Thread(target=drive)
    thread.start()
    out = tmp_path / "view.png"
    try:
        rc = main(["viewer", "--pub", pub.endpoint, "--router", srv.endpoint, "--headless",
                   "--out", str(out), "--duration", "1.0"])  # fmt: skip
    finally:
        stop.set()
        thread.join()
        pub.close()
    assert rc == 0
    import matplotlib.image

    img = matplotlib.image.imread(str(out))
    assert img.shape[0] > 500 and img.shape[1] > 500
    dark = (img[:, :, :3].max(axis=2) < 0.1).sum()  # the black walls
    red = ((img[:, :, 0] > 0.8) & (img[:, :, 1] < 0.3) & (img[:, :, 2] < 0.3)).sum()
    assert dark > 1000 and red > 20


def test_headless_without_daemon_fails_clearly(tmp_path, capsys) -> None:
    rc = main(["viewer", "--connect", "tcp://127.0.0.1:9", "--headless", "--out",
               str(tmp_path / "x.png"), "--duration", "0.3"])  # fmt: skip
    assert rc == 1 and "no map received" in capsys.readouterr().err
    assert (tmp_path / "x.png").exists()


def test_map_view_follows_growth(ctx, server_factory, tmp_path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    config = make_config()
    with StreamPublisher(ctx, config) as pub:
        srv = server_factory(config, pub.map_snapshot)
        client = StreamClient(pub.endpoint, srv.endpoint, ctx=ctx)
        grid = _room()
        pub.publish_map(grid, (0.0, 0.0), 0.05)
        assert wait_for(lambda: client.map.state is not None, step=lambda: client.poll(0.01))
        fig = Figure()
        FigureCanvasAgg(fig)
        view = MapView(fig.add_subplot(1, 1, 1))
        assert view.update(client)
        np.testing.assert_array_equal(view.image.get_array(), map_image(grid))
        assert view.ax.get_xlim() == (0.0, 5.0)
        bigger = np.pad(grid, ((0, 0), (20, 0)), constant_values=-1)
        step = lambda: (pub.publish_pose(time.monotonic(), 0, 0, 0), client.poll(0.01))  # noqa: E731
        assert wait_for(lambda: client.pose is not None, step=step)  # subscribed
        pub.publish_map(bigger, (-1.0, 0.0), 0.05)
        assert wait_for(lambda: grid_of(client).shape == bigger.shape, step=step)
        assert view.update(client)
        assert view.ax.get_xlim() == (-1.0, 5.0)
        np.testing.assert_array_equal(view.image.get_array(), map_image(bigger))
        png = render_png(client, tmp_path / "growth.png")
        assert png.stat().st_size > 1000
        # with a panel of its own the status text never covers the map
        fig = Figure(figsize=(8, 9.6))
        FigureCanvasAgg(fig)
        gs = fig.add_gridspec(2, 1, height_ratios=(5, 1))
        panel = MapView(fig.add_subplot(gs[0]), text_ax=fig.add_subplot(gs[1]))
        panel.update(client)
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        text_box = panel.text.get_window_extent(renderer)
        map_box = panel.ax.get_window_extent(renderer)
        assert "map " in panel.text.get_text() and text_box.height > 0
        assert text_box.y1 <= map_box.y0, (text_box, map_box)
        # overlaid (no panel), it sits inside the map axes
        assert view.text.axes is view.ax
        client.close()


def test_option_errors_are_clear(capsys) -> None:
    assert main(["viewer", "--headless"]) == 2
    assert "--headless needs --out" in capsys.readouterr().err
    assert main(["viewer", "--server-key", "x" * 40, "--headless", "--out", "x.png"]) == 2
    assert "go together" in capsys.readouterr().err
    assert main(["viewer", "--connect", "tcp://nohost", "--headless", "--out", "x.png"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_window_mode_without_display_is_refused(monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["viewer", "--connect", "tcp://127.0.0.1:9"]) == 2
    assert "--headless --out" in capsys.readouterr().err


def test_keygen_makes_usable_pairs(tmp_path, capsys) -> None:
    assert main(["viewer", "--keygen", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    public = curve.load_public_key(tmp_path / "viewer.key").decode()
    assert public in text and "curve_server_secret_key_file" in text
    sec = curve.client_security(tmp_path / "server.key", tmp_path / "viewer.key_secret")
    assert len(sec.secret_key) == 40
    assert main(["viewer", "--keygen", str(tmp_path)]) == 2  # never overwrites
    assert "not overwriting" in capsys.readouterr().err


def test_window_controller_drives_through_the_daemon(ctx, server_factory) -> None:
    """Keys -> commands at >= 20 Hz -> the daemon's CommandServer; release -> stop, silence."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from carslam.viewer.app import TIMER_PERIOD_S, WindowController
    from carslam.viewer.teleop import KeyboardTeleop

    config = make_config(teleop_enabled=True)
    with StreamPublisher(ctx, config) as pub:
        srv = server_factory(config, pub.map_snapshot)
        client = StreamClient(pub.endpoint, srv.endpoint, ctx=ctx)
        fig = Figure()
        FigureCanvasAgg(fig)
        controller = WindowController(
            client, KeyboardTeleop(max_throttle_pct=25), MapView(fig.add_subplot(1, 1, 1))
        )
        now = 0.0
        controller.on_key("e", True, now)
        controller.on_key("up", True, now)
        for _ in range(25):  # one second of timer ticks with "up" held
            now += TIMER_PERIOD_S
            controller.on_timer(now)
            time.sleep(0.005)  # (simulated time; a little real time for the I/O thread)
        controller.on_key("up", False, now)
        for _ in range(25):
            now += TIMER_PERIOD_S
            controller.on_timer(now)
            time.sleep(0.002)
        assert wait_for(lambda: client.last_ack is not None and len(srv.commands) >= 27,
                        step=lambda: client.poll(0.01))  # fmt: skip
        time.sleep(0.1)
        cmds = srv.commands
        driving = [c for c in cmds if c.throttle_pct == 25]
        assert len(driving) >= 25 and all(c.enable for c in driving)  # 25 Hz for 1 s
        assert cmds[-1].throttle_pct == 0 and cmds[-1].enable  # one stop, then silence
        assert len(cmds) == len(driving) + 2  # + the "e" press before "up"
        assert [c.seq for c in cmds] == sorted(c.seq for c in cmds)
        assert "ENABLED" in view_text(controller)
        client.close()


def view_text(controller) -> str:
    return controller.view.text.get_text()


def test_x_starts_and_pauses_the_daemons_explorer(ctx, server_factory) -> None:
    """The viewer's ``x``: an explore request to the daemon's ROUTER, start then pause."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from carslam.viewer.app import WindowController
    from carslam.viewer.teleop import KeyboardTeleop

    calls: list[str] = []
    state = ["idle"]

    def hook(action: str, client: str):
        calls.append(action)
        if action != "status":
            state[0] = {"start": "exploring", "pause": "paused", "stop": "stopped"}[action]
        return True, "", state[0], {"commands": 3}

    config = make_config(teleop_enabled=True)
    with StreamPublisher(ctx, config) as pub:
        srv = server_factory(config, pub.map_snapshot)
        srv.server.handler.explore = hook
        client = StreamClient(pub.endpoint, srv.endpoint, ctx=ctx)
        fig = Figure()
        FigureCanvasAgg(fig)
        controller = WindowController(client, KeyboardTeleop(), MapView(fig.add_subplot(1, 1, 1)))
        controller.on_key("x", True, 0.0)
        assert wait_for(lambda: client.explore_status is not None, step=lambda: client.poll(0.01))
        assert calls == ["start"] and client.explore_status.state == "exploring"
        controller.on_key("x", False, 0.1)
        controller.on_key("x", True, 0.5)
        assert wait_for(
            lambda: client.explore_status.state == "paused", step=lambda: client.poll(0.01)
        )
        assert calls == ["start", "pause"] and srv.commands == []  # no teleop command at all
        controller.on_timer(1.0)  # the text panel shows it
        assert "explore paused" in view_text(controller)
        client.close()
