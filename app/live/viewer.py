"""The live 3D view (viser): the latest frame's rain-noise points in the crop box, updated as
the stream goes, with the prediction and the status line in the side panel.

Updates run on their own thread at most ``max_rate_hz`` (the browser does not need 10 Hz of
point clouds to follow the rain) and send at most ``max_points`` points.
"""

from __future__ import annotations

import threading

import numpy as np
import viser

from app.viewer.scene import SENSOR_HEIGHT_M, box_edges, intensity_colors


def estimate_text(p: dict, cutoff: float) -> str:
    """The live estimate as markdown: the number below the cutoff, else *uncertain* with the
    mixture's 5-95 % range (the rule of ``rainfall_core.evaluation.kept_by_cutoff``)."""
    from rainfall_core.evaluation import kept_by_cutoff

    if kept_by_cutoff(p["error_prob"], cutoff):
        return f"**{p['prediction_mmh']:.1f} mm/h** (error probability {p['error_prob']:.0%})"
    band = f" · 5–95 %: {p['band_lo_mmh']:.1f}–{p['band_hi_mmh']:.1f} mm/h" if "band_lo_mmh" in p else ""
    return f"**uncertain** (error probability {p['error_prob']:.0%}){band}"


class LiveViewer:
    def __init__(self, service, *, host: str = "127.0.0.1", port: int = 8080, max_rate_hz: float = 5.0,
                 max_points: int = 20000, cutoff=None) -> None:
        from rainfall_core.settings import CUTOFF

        self.service = service
        #: () -> the shared error-probability cutoff (the inspector state's; default the settings')
        self.cutoff = cutoff or (lambda: CUTOFF.default)
        self.max_points = max_points
        self.period = 1.0 / max_rate_hz
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="medium", dark_mode=False, show_logo=False)
        self.server.gui.set_panel_label("lidar-rainfall live")
        scene = self.server.scene
        scene.set_up_direction("+z")
        box = service.box
        cam = self.server.initial_camera
        cam.position = (-1.6 * box.size_m, -1.2 * box.size_m, 0.9 * box.size_m)
        cam.look_at = (0.0, 0.0, 0.0)
        scene.add_grid("/ground", width=40.0, height=40.0, cell_size=1.0, section_size=5.0,
                       position=(0.0, 0.0, -SENSOR_HEIGHT_M), cell_color=(225, 225, 225), section_color=(190, 190, 190))
        # Only a declared vehicle is drawn (a session manifest's [vehicle]), as in the session view:
        # a made-up car around a tripod-mounted sensor misleads.
        body = getattr(service, "vehicle", None)
        self.vehicle = None if body is None else scene.add_box(
            "/vehicle", color=(70, 90, 120), dimensions=body.dimensions_m, position=body.center_m,
            opacity=0.3, cast_shadow=False, receive_shadow=False)
        scene.add_frame("/sensor", axes_length=0.6, axes_radius=0.04, origin_radius=0.12)
        scene.add_line_segments("/crop_box", box_edges(box.size_m, box.z_min_m, box.z_max_m), colors=(30, 30, 30),
                                thickness=2.0, thickness_units="screen")
        self.noise = scene.add_point_cloud("/noise", np.zeros((1, 3), np.float32), colors=(255, 0, 0), point_size=0.07,
                                           point_shape="circle", point_shading="flat", precision="float32")
        self.estimate_md = self.server.gui.add_markdown("waiting for the stream…")
        self.status_md = self.server.gui.add_markdown("")
        self._stop = threading.Event()
        self._last = None
        self._thread = threading.Thread(target=self._loop, name="rainfall-live-view", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _loop(self) -> None:
        runner = self.service.runner
        while not self._stop.wait(self.period):
            pts = runner.latest_noise()
            if pts is not None and pts is not self._last:
                self._last = pts
                if len(pts) > self.max_points:
                    pts = pts[np.linspace(0, len(pts) - 1, self.max_points).astype(int)]
                xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32)
                if len(xyz) == 0:
                    xyz = np.zeros((1, 3), np.float32)
                    colors = np.zeros((1, 3), np.uint8)
                else:
                    colors = intensity_colors(pts["intensity"])
                self.noise.points = xyz
                self.noise.colors = colors
            st = runner.status()
            step = runner.step()
            if getattr(self.service, "mismatch", ()):
                self.estimate_md.content = f"**No estimate**: {self.service.describe()['match']['note']}"
            elif step is not None and "posterior" in step:
                self.estimate_md.content = estimate_text(step["posterior"], self.cutoff())
            elif st["learning_background"]:
                self.estimate_md.content = "learning the background…"
            src = st["source"]
            self.status_md.content = (f"{st['frame_rate_hz']:.1f} fps · latency {st['latency_ms'] or 0:.0f} ms · "
                                      f"lost packets {src['lost_packets']} · dropped frames {st['frames_dropped']}"
                                      + (f"  \n{src['message']}" if src.get("message") else ""))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.server.stop()
