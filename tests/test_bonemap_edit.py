"""Bone-map editing (issue 4, "a way to edit the map and save it as a new preset").

- ``intercmdm_core.motion.bonemap``: the user preset folder (``$INTERCMDM_BONE_MAPS``, pointed at a
  temporary folder here), which ``list_bone_maps`` / ``find_bone_map`` / ``auto_detect`` search before
  the shipped presets (a user preset shadows a shipped one of the same name), and ``save_bone_map``'s
  refusals.
- The add-on, installed from its built zip as in test_addon.py and driven through ``bpy.ops``: a
  mannequin with a renamed bone that the detection misses, Edit Bone Map, pick the renamed bone, Save
  as Preset, and the preset is then what generation (``plan_job``) and the retargeter resolve.
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest

from intercmdm_core.motion import bonemap
from intercmdm_core.motion.skeleton import JOINT_NAMES

REPO = Path(__file__).resolve().parents[1]
TINY = "builtin:tiny"


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    d = tmp_path / "user_bone_maps"
    monkeypatch.setenv(bonemap.USER_DIR_ENV, str(d))
    return d


def _mannequin_names(**renamed):
    return [renamed.get(n, n) for n in JOINT_NAMES]


# -- bonemap: the user preset folder ------------------------------------------------------------------
def test_user_dir_from_env_or_config_home(tmp_path, monkeypatch):
    monkeypatch.setenv(bonemap.USER_DIR_ENV, str(tmp_path / "maps"))
    assert bonemap.user_bone_map_dir() == tmp_path / "maps"
    assert bonemap.bone_map_dirs() == [tmp_path / "maps", bonemap.BONE_MAP_DIR]
    assert bonemap.bone_map_dirs(tmp_path) == [tmp_path]
    monkeypatch.delenv(bonemap.USER_DIR_ENV)
    if sys.platform != "win32":
        monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
        assert bonemap.user_bone_map_dir() == tmp_path / "xdg" / "intercmdm" / "bone_maps"
        monkeypatch.delenv("XDG_CONFIG_HOME")
        monkeypatch.setenv("HOME", str(tmp_path / "home"))
        assert bonemap.user_bone_map_dir() == tmp_path / "home" / ".config" / "intercmdm" / "bone_maps"


def test_save_then_list_find_and_detect(user_dir):
    shipped = bonemap.list_bone_maps()
    assert "mannequin" in shipped and not user_dir.exists()
    bm = bonemap.find_bone_map("mannequin")
    bm["joints"]["left_knee"] = ["shin_L"]
    bm["units_to_m"], bm["extra"] = 0.01, {"kept": True}
    path = bonemap.save_bone_map(bm, "my_rig")
    assert path == user_dir / "my_rig.json" and path.is_file()
    assert not list(user_dir.glob(".*"))                          # no temporary file left
    on_disk = json.loads(path.read_text())
    assert on_disk["name"] == "my_rig" and on_disk["joints"]["left_knee"] == "shin_L"
    assert on_disk["extra"] == {"kept": True}
    assert bonemap.list_bone_maps() == sorted(shipped + ["my_rig"])
    assert bonemap.bone_map_path("my_rig") == path
    loaded = bonemap.find_bone_map("my_rig")
    assert loaded["joints"]["left_knee"] == ["shin_L"] and loaded["units_to_m"] == 0.01
    names = _mannequin_names(left_knee="shin_L")
    assert bonemap.auto_detect(names) == ("my_rig", 1.0)
    assert bonemap.resolve("my_rig", names)["left_knee"] == "shin_L"
    # an explicit folder is searched alone
    assert bonemap.list_bone_maps(bonemap.BONE_MAP_DIR) == shipped
    assert bonemap.auto_detect(names, path=bonemap.BONE_MAP_DIR)[0] == "mannequin"
    partial = bonemap.resolve_partial("mannequin", names)
    assert partial["left_knee"] is None and partial["right_knee"] == "right_knee"


def test_user_preset_shadows_a_shipped_one(user_dir):
    user_dir.mkdir()
    bm = bonemap.find_bone_map("mixamo")
    bm["joints"]["head"] = ["MyHead"]
    bm["description"] = "mine"
    (user_dir / "mixamo.json").write_text(json.dumps(bm))
    assert bonemap.list_bone_maps().count("mixamo") == 1
    assert bonemap.bone_map_path("mixamo") == user_dir / "mixamo.json"
    assert bonemap.find_bone_map("mixamo")["description"] == "mine"
    assert bonemap.find_bone_map("mixamo", path=bonemap.BONE_MAP_DIR)["description"] != "mine"
    assert bonemap.is_shipped_bone_map("mixamo") and not bonemap.is_shipped_bone_map("my_rig")
    mixamo_names = [a[0] for a in bm["joints"].values()]
    assert bonemap.auto_detect(mixamo_names) == ("mixamo", 1.0)      # the user's version


@pytest.mark.parametrize("name", ["", "   ", "my rig", "../evil", "a/b", "a\\b", "a.b", "-x", "con", "x" * 65,
                                  "caf\u00e9", None])
def test_save_refuses_names_that_are_not_identifiers(user_dir, name):
    with pytest.raises(ValueError, match="name"):
        bonemap.save_bone_map(bonemap.find_bone_map("mannequin"), name)
    assert not user_dir.exists()


def test_save_refuses_shipped_invalid_and_existing(user_dir, tmp_path):
    shipped_files = {p.name: p.read_bytes() for p in bonemap.BONE_MAP_DIR.glob("*.json")}
    bm = bonemap.find_bone_map("mannequin")
    with pytest.raises(ValueError, match="shipped"):
        bonemap.save_bone_map(bm, "mixamo")
    with pytest.raises(ValueError, match="shipped"):
        bonemap.save_bone_map(bm, "brand_new", path=bonemap.BONE_MAP_DIR)
    bad = dict(bm, joints={k: v for k, v in bm["joints"].items() if k != "left_wrist"})
    with pytest.raises(ValueError, match="left_wrist"):
        bonemap.save_bone_map(bad, "mine")
    with pytest.raises(ValueError, match="cannot save"):
        (tmp_path / "a_file").write_text("")
        bonemap.save_bone_map(bm, "mine", path=tmp_path / "a_file" / "sub")
    first = bonemap.save_bone_map(bm, "mine")
    with pytest.raises(bonemap.BoneMapExistsError, match="already exists"):
        bonemap.save_bone_map(dict(bm, description="second"), "mine")
    assert bonemap.find_bone_map("mine")["description"] != "second"
    assert bonemap.save_bone_map(dict(bm, description="second"), "mine", overwrite=True) == first
    assert bonemap.find_bone_map("mine")["description"] == "second"
    other = bonemap.save_bone_map(bm, "elsewhere", path=tmp_path / "other")
    assert other == tmp_path / "other" / "elsewhere.json" and "elsewhere" not in bonemap.list_bone_maps()
    assert {p.name: p.read_bytes() for p in bonemap.BONE_MAP_DIR.glob("*.json")} == shipped_files


# -- the add-on -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ext(tmp_path_factory, install_extension):
    """The extension built into a zip, installed into a fresh local repository and enabled (as in
    test_addon.py); yields the add-on module."""
    with install_extension(tmp_path_factory, "InterCMDM bone-map test repo") as mod:
        yield mod


@pytest.fixture
def scene(ext, user_dir):
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps = 30
    sc.intercmdm.checkpoint = TINY
    prefs = ext.addon.deps.preferences()
    prefs.interpreter, prefs.python_path = "AUTO", ""
    return sc


def _sub(ext, name):
    """A module of the installed add-on (``mannequin`` and ``retarget`` are imported on first use)."""
    return importlib.import_module(f"{ext.__name__}.addon.{name}")


def _mannequin(ext, name):
    return _sub(ext, "mannequin").create_mannequin(name, with_body=False)


def _error(match, op, **kw):
    with pytest.raises(RuntimeError, match=match):
        op(**kw)


class _Rec:
    """A layout that records every call (name, args, kwargs) and the alert flag of its rows."""

    def __init__(self, log):
        self.log, self.alert = log, False

    def __setattr__(self, k, v):
        object.__setattr__(self, k, v)

    def __getattr__(self, name):
        def call(*a, **kw):
            child = _Rec(self.log)
            self.log.append((name, a, kw, self))
            return child
        return call


def test_edit_a_missed_joint_save_it_and_generate_with_it(scene, ext, user_dir):
    import bpy
    gen, bme, rt, props = ext.addon.generation, ext.addon.ops_bonemap, _sub(ext, "retarget"), scene.intercmdm
    obj = _mannequin(ext, "Rig")
    obj.data.bones["left_knee"].name = "shin_L"
    other = _mannequin(ext, "Other")
    props.person1, props.person2, props.person2_map = obj, other, "mannequin"
    it = props.segments.add()
    it.text, it.seconds = "two people wave", 1.0
    with pytest.raises(ext.addon.common.UserError, match="left_knee"):                  # detection misses the knee
        gen.plan_job(bpy.context, "generate")

    _error("Choose the observed armature", bpy.ops.intercmdm.bone_map_edit, who="observed")
    assert bpy.ops.intercmdm.bone_map_edit(who="person1") == {"FINISHED"}
    rows = {e.joint: e.bone for e in props.bone_map_edit}
    assert list(rows) == list(JOINT_NAMES) and rows["left_knee"] == ""
    assert all(rows[j] == j for j in JOINT_NAMES if j != "left_knee")
    assert props.bone_map_edit_object == obj and props.bone_map_edit_base == "mannequin"
    assert props.bone_map_edit[props.bone_map_edit_index].joint == "left_knee"      # the first gap

    # the editor draws, the empty joint highlighted, its bone picked from the armature's bones
    log = []
    ext.addon.INTERCMDM_PT_bone_map.draw(type("P", (), {"layout": _Rec(log)})(), bpy.context)
    assert any(c[0] == "template_list" and "bone_map_edit" in c[1] for c in log)
    assert any(c[0] == "operator" and c[1] == ("intercmdm.bone_map_save",) for c in log)
    for i, item in enumerate(props.bone_map_edit):
        log = []
        ext.addon.INTERCMDM_UL_bone_map.draw_item(None, bpy.context, _Rec(log), props, item, 0, props,
                                                  "bone_map_edit_index", i)
        search = next(c for c in log if c[0] == "prop_search")
        assert search[1][1:] == ("bone", obj.data, "bones")
        assert search[3].alert == (item.joint == "left_knee")

    knee = next(e for e in props.bone_map_edit if e.joint == "left_knee")
    save = bpy.ops.intercmdm.bone_map_save
    _error("Give the new bone-map preset a name", save, name="  ")
    _error("Pick a bone for 1 joint.*left_knee", save, name="rig_fixed")
    knee.bone = "no_such_bone"
    _error("has no bone.*left_knee -> 'no_such_bone'", save, name="rig_fixed")
    knee.bone = "shin_L"
    _error("cannot name a bone-map preset", save, name="rig fixed")
    _error("shipped", save, name="mannequin")
    assert not user_dir.exists() and props.person1_map == ""

    assert save(name="rig_fixed") == {"FINISHED"}
    assert (user_dir / "rig_fixed.json").is_file() and props.person1_map == "rig_fixed"
    assert "rig_fixed" in ext.addon.common.bone_map_presets()
    _error("already exists.*Overwrite", save, name="rig_fixed")
    assert save(name="rig_fixed", overwrite=True) == {"FINISHED"}

    assert rt.resolve_bone_map(obj, "rig_fixed")["left_knee"] == "shin_L"
    assert rt.resolve_bone_map(obj)["left_knee"] == "shin_L"              # now auto-detected too
    plan = gen.plan_job(bpy.context, "generate")
    assert plan.targets[0].map_name == "rig_fixed" and plan.targets[0].mapping["left_knee"] == "shin_L"

    assert bme.suggest_preset_name("Rig.001 (copy)") == "rig_001_copy"
    assert bme.suggest_preset_name("\u00e9\u00e9") == "my_rig"
    assert bpy.ops.intercmdm.bone_map_discard() == {"FINISHED"}
    assert len(props.bone_map_edit) == 0 and not ext.addon.INTERCMDM_PT_bone_map.poll(bpy.context)
    assert not bpy.ops.intercmdm.bone_map_save.poll()


def test_edit_observed_and_unknown_preset(scene, ext, user_dir):
    import bpy
    props = scene.intercmdm
    obj = _mannequin(ext, "Obs")
    props.observed, props.observed_map = obj, "no_such_preset"
    _error("unknown bone map 'no_such_preset'", bpy.ops.intercmdm.bone_map_edit, who="observed")
    props.observed_map = ""
    assert bpy.ops.intercmdm.bone_map_edit(who="observed") == {"FINISHED"}
    assert props.bone_map_edit_who == "observed" and props.bone_map_edit_base == "mannequin"
    props.bone_map_edit[0].bone = "spine1"            # one bone for two joints: saved, with a note
    assert bpy.ops.intercmdm.bone_map_save(name="obs-map") == {"FINISHED"}
    assert props.observed_map == "obs-map" and props.person1_map == ""
    assert bonemap.find_bone_map("obs-map")["joints"]["pelvis"] == ["spine1"]
