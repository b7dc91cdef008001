"""The registry: lazy listing, close matches, entry-point plugins from a fake dist-info, broken plugins."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from bevkit.transforms import (
    DISABLE_AUTOLOAD_ENV,
    NotATransformError,
    PluginLoadError,
    PluginWarning,
    UnknownTransformError,
    ViewTransform,
    available_transforms,
    check_transforms,
    get_transform_class,
)

FAKE_DIST = "fake-bevkit-plugin"
FAKE_MODULES = ("fake_bev_transforms", "fake_broken_transform")

ENTRY_POINTS = """\
[bevkit.transforms]
fake_ok = fake_bev_transforms:FakeTransform
fake_broken = fake_broken_transform:Broken
fake_missing = fake_module_that_is_not_installed:Missing
fake_not_a_transform = fake_bev_transforms:NotATransform
lss = fake_bev_transforms:FakeTransform

[console_scripts]
unrelated = fake_bev_transforms:main
"""

FAKE_TRANSFORM_SOURCE = """
from dataclasses import dataclass

from bevkit.transforms import TransformOutput, ViewTransform


@dataclass
class FakeConfig:
    scale: float = 1.0


class FakeTransform(ViewTransform):
    name = "fake_ok"
    description = "a fake transform from a fake dist-info"
    paper_url = "https://example.org/fake"
    Config = FakeConfig


class NotATransform:
    pass
"""


@pytest.fixture
def fake_site(tmp_path, monkeypatch):
    """A directory on sys.path holding a dist-info with entry points, as pip would leave it, without pip."""
    site = tmp_path / "site"
    dist_info = site / "fake_bevkit_plugin-1.0.dist-info"
    dist_info.mkdir(parents=True)
    (dist_info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {FAKE_DIST}\nVersion: 1.0\n"
        "Summary: Fake plugin for the registry tests\n"
    )
    (dist_info / "entry_points.txt").write_text(ENTRY_POINTS)
    (site / "fake_bev_transforms.py").write_text(textwrap.dedent(FAKE_TRANSFORM_SOURCE))
    # Importable file, broken import: a missing third-party dependency.
    (site / "fake_broken_transform.py").write_text("import a_dependency_that_is_not_installed_anywhere\n")
    monkeypatch.syspath_prepend(str(site))
    for name in FAKE_MODULES:
        monkeypatch.delitem(sys.modules, name, raising=False)
    yield site
    for name in FAKE_MODULES:
        sys.modules.pop(name, None)


def names_and_origins():
    return {info.name: info.origin for info in available_transforms()}


def test_listing_imports_no_transform_and_no_plugin():
    code = (
        "import sys, warnings; warnings.simplefilter('ignore')\n"
        "from bevkit.transforms import available_transforms\n"
        "infos = available_transforms()\n"
        "lazy = ('bevkit.transforms.lss', 'bevkit.transforms.simplebev', 'bevkit.transforms.splat2bev',"
        " 'bevkit_plugins', 'bevkit.models', 'timm')\n"
        "loaded = [m for m in sys.modules if m.startswith(lazy)]\n"
        "print(sorted(i.name for i in infos), loaded)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().endswith("[]"), out
    assert "'lss'" in out and "'simplebev'" in out and "'splat2bev'" in out


def test_builtins_are_listed_with_static_descriptions():
    infos = {i.name: i for i in available_transforms()}
    assert infos["lss"].origin == "builtin" and infos["lss"].target == "bevkit.transforms.lss:LSSTransform"
    assert infos["simplebev"].target == "bevkit.transforms.simplebev:SimpleBEVTransform"
    assert infos["splat2bev"].target == "bevkit.transforms.splat2bev:Splat2BEVTransform"
    # The static description is the class's own.
    assert infos["lss"].description == get_transform_class("lss").description
    assert infos["simplebev"].description == get_transform_class("simplebev").description


def test_unknown_name_suggests_the_close_match_and_lists_all():
    with pytest.raises(UnknownTransformError) as err:
        get_transform_class("simplbev")
    message = str(err.value)
    assert "did you mean 'simplebev'?" in message
    assert "lss" in message and "splat2bev" in message and "\n" not in message
    with pytest.raises(UnknownTransformError, match="available: lss, simplebev"):
        get_transform_class("zzzzzz")


def test_plugin_discovered_from_fake_dist_info_without_pip(fake_site):
    with pytest.warns(PluginWarning):  # the broken entries of the same fake distribution
        origins = names_and_origins()
    assert origins["fake_ok"] == f"plugin:{FAKE_DIST}"
    with pytest.warns(PluginWarning):
        info = next(i for i in available_transforms() if i.name == "fake_ok")
    assert info.target == "fake_bev_transforms:FakeTransform"
    assert info.description == "Fake plugin for the registry tests"  # the distribution's summary
    assert "unrelated" not in origins  # other entry-point groups are not transforms
    assert "fake_bev_transforms" not in sys.modules  # listed, not imported
    cls = get_transform_class("fake_ok")
    assert issubclass(cls, ViewTransform) and cls.name == "fake_ok"
    assert "fake_bev_transforms" in sys.modules


def test_broken_plugins_warn_on_listing_fail_clearly_on_selection_and_spare_the_others(fake_site):
    with pytest.warns(PluginWarning) as record:
        origins = names_and_origins()
    messages = [str(w.message) for w in record]
    # A plugin whose module is not installed is caught by the listing itself, without importing anything.
    assert any("fake_missing" in m and FAKE_DIST in m and "not installed" in m for m in messages)
    # A plugin may not shadow a built-in.
    assert any("'lss'" in m and "built-in" in m for m in messages)
    assert origins["lss"] == "builtin"
    assert "fake_broken_transform" not in sys.modules

    with pytest.raises(PluginLoadError) as err:
        get_transform_class("fake_broken")
    assert FAKE_DIST in str(err.value) and "a_dependency_that_is_not_installed_anywhere" in str(err.value)
    with pytest.raises(PluginLoadError, match=FAKE_DIST):
        get_transform_class("fake_missing")
    with pytest.raises(NotATransformError, match="not a subclass"):
        get_transform_class("fake_not_a_transform")

    # --check imports every one: the broken ones fail with a warning, the others load.
    with pytest.warns(PluginWarning):
        checks = {c.name: c for c in check_transforms()}
    assert not checks["fake_broken"].ok and FAKE_DIST in checks["fake_broken"].error
    assert not checks["fake_missing"].ok and not checks["fake_not_a_transform"].ok
    assert checks["fake_ok"].ok and checks["lss"].ok and checks["simplebev"].ok
    assert get_transform_class("lss").name == "lss"
    assert get_transform_class("fake_ok").name == "fake_ok"


def test_env_var_turns_entry_points_off(fake_site, monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    origins = names_and_origins()
    assert set(origins) == {"lss", "simplebev", "splat2bev"}
    with pytest.raises(UnknownTransformError, match=DISABLE_AUTOLOAD_ENV):
        get_transform_class("fake_ok")
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    with pytest.warns(PluginWarning):
        assert "fake_ok" in names_and_origins()


def test_installed_bevkit_plugins_distribution_provides_ipm():
    # Installed with `pip install -e bevkit_plugins`; found through its entry point only.
    origins = names_and_origins()
    assert origins.get("ipm") == "plugin:bevkit-plugins", (
        "bevkit_plugins is not installed: run `pip install -e bevkit_plugins`"
    )
    assert get_transform_class("ipm").__module__ == "bevkit_plugins.ipm"


def test_direct_module_class_target(fake_site):
    cls = get_transform_class("fake_bev_transforms:FakeTransform")
    assert cls.name == "fake_ok"
    with pytest.raises(PluginLoadError, match="no attribute"):
        get_transform_class("fake_bev_transforms:Nope")
