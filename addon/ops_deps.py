"""The worker's Python: install the dependencies into the extension's folder, check a Python."""
from __future__ import annotations

import os

import bpy
from bpy.props import StringProperty
from bpy.types import Operator

from . import deps
from .common import redraw_ui, runtime

# -- dependencies ----------------------------------------------------------------------------------------
_INSTALLER: deps.Installer | None = None


class INTERCMDM_OT_install_dependencies(Operator):
    """pip-install torch, numpy, safetensors, tqdm, tokenizers and the demo model's text encoder into the extension's own folder"""
    bl_idname = "intercmdm.install_dependencies"
    bl_label = "Install Dependencies"
    bl_options = {"REGISTER"}

    packages: StringProperty(name="Packages", default="", options={"SKIP_SAVE"},
                             description="Space-separated packages (empty: " + " ".join(deps.PACKAGES) + ")")
    packages_no_deps: StringProperty(name="Packages without dependencies", default="", options={"SKIP_SAVE"},
                                     description="Space-separated packages installed afterwards without their "
                                     "dependencies (empty: " + " ".join(deps.NO_DEPS_PACKAGES) + " when Packages is "
                                     "empty too, else none)")

    _timer = None

    def execute(self, context):
        global _INSTALLER
        rt = runtime(context)
        prefs = deps.preferences(context)
        find_links = bpy.path.abspath(getattr(prefs, "pip_find_links", "")) if prefs else ""
        if find_links and not os.path.isdir(find_links):
            msg = f"The local wheels folder {find_links!r} does not exist"
            rt.install_status = msg
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        if not bpy.app.online_access and not find_links:
            msg = ("Online access is off: enable 'Allow Online Access' in Edit > Preferences > System > "
                   "Network, then press Install Dependencies again (or give a folder of local wheels, or set a "
                   "Python path that has torch)")
            rt.install_status = msg
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        if _INSTALLER is not None and not _INSTALLER.done.is_set():
            self.report({"WARNING"}, "The dependencies are already being installed")
            return {"CANCELLED"}
        target = deps.deps_dir(create=True)
        packages = self.packages.split() or list(deps.PACKAGES)
        no_deps = self.packages_no_deps.split() or ([] if self.packages.split() else list(deps.NO_DEPS_PACKAGES))
        _INSTALLER = deps.Installer(deps.blender_python(), target, packages=packages,
                                    index_url=getattr(prefs, "torch_index_url", "") if prefs else "",
                                    find_links=find_links, no_deps_packages=no_deps).start()
        rt.installing = True
        rt.install_status = f"Installing into {target}..."
        if bpy.app.background or context.window is None:
            _INSTALLER.done.wait()
            return self._finish(context)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        inst = _INSTALLER
        lines = inst.poll() if inst else []
        if lines:
            runtime(context).install_status = lines[-1][:200]
        redraw_ui()
        if inst is None or inst.done.is_set():
            context.window_manager.event_timer_remove(self._timer)
            return self._finish(context)
        return {"PASS_THROUGH"}

    def _finish(self, context):
        rt = runtime(context)
        rt.installing = False
        inst = _INSTALLER
        if inst is None or inst.returncode != 0:
            msg = f"Installing the dependencies failed: {inst.error if inst else 'not started'}"
            rt.install_status = msg
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        rt.install_status = f"Dependencies installed in {inst.target}"
        self.report({"INFO"}, rt.install_status)
        redraw_ui()
        return {"FINISHED"}


class INTERCMDM_OT_check_python(Operator):
    """Import torch in the chosen Python (in a child process) and show what it finds"""
    bl_idname = "intercmdm.check_python"
    bl_label = "Check Python"
    bl_options = {"REGISTER"}

    def execute(self, context):
        rt = runtime(context)
        deps.forget_probes()
        res = deps.resolve(deps.preferences(context))
        if not res.ok:
            rt.python_status = res.message
            self.report({"ERROR"}, res.message)
            return {"CANCELLED"}
        info = deps.probe(res.interpreter, refresh=True)
        rt.python_status = f"{res.interpreter.label}: {deps.probe_summary(info)}"
        if not info.get("ok"):
            self.report({"ERROR"}, rt.python_status + ". " + deps.HOW_TO_FIX)
            return {"CANCELLED"}
        self.report({"WARNING"} if deps.text_missing_note(info) else {"INFO"}, rt.python_status)
        return {"FINISHED"}


classes = (INTERCMDM_OT_install_dependencies, INTERCMDM_OT_check_python)
