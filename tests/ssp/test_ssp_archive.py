"""Reading an SSP archive that is damaged or hostile (cosim/ssp/ssd.py): one line naming the file."""

import stat
import struct
import zipfile

import pytest
from ssp_helpers import _edit

from cosim.base.errors import ConfigurationError
from cosim.ssp import read_ssp, run_ssp
from cosim.ssp import ssd as ssd_module


def _members(ssp):
    with zipfile.ZipFile(ssp) as archive:
        return [(info, archive.read(info)) for info in archive.infolist()]


def test_only_the_ssd_and_the_fmus_it_references_are_extracted(parking_ssp, tmp_path):
    out = tmp_path / "extra.ssp"
    with zipfile.ZipFile(out, "w") as archive:
        for info, data in _members(parking_ssp):
            archive.writestr(info, data)
        archive.writestr("junk/unreferenced.bin", b"x" * 1000)
    system = read_ssp(out)
    try:
        base = system.components["plant"].fmu.parent.parent
        extracted = sorted(str(p.relative_to(base)) for p in base.rglob("*") if p.is_file())
        assert "junk/unreferenced.bin" not in extracted
        assert extracted == sorted(["SystemStructure.ssd", *(f"resources/{p.name}" for p in
                                                             base.joinpath("resources").glob("*.fmu"))])
    finally:
        system.close()


def _bomb(parking_ssp, out, declared):
    """The parking SSP with its plant FMU's header declaring ``declared`` uncompressed bytes."""
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as archive:
        for info, data in _members(parking_ssp):
            archive.writestr(info, data)
    raw = bytearray(out.read_bytes())
    # the central directory entry of the plant FMU: its uncompressed size at offset 24
    name = b"resources/EpsPlant.fmu"
    at = raw.find(name, raw.find(b"PK\x01\x02")) - 46
    assert raw[at:at + 4] == b"PK\x01\x02"
    raw[at + 24:at + 28] = struct.pack("<I", declared)
    out.write_bytes(bytes(raw))
    return out


def test_a_member_declaring_more_than_the_cap_is_refused_before_extraction(parking_ssp, tmp_path):
    names = [info.filename for info, _ in _members(parking_ssp)]
    assert "resources/EpsPlant.fmu" in names, names
    bomb = _bomb(parking_ssp, tmp_path / "bomb.ssp", 0xFFFFFFF0)
    with pytest.raises(ConfigurationError) as caught:
        read_ssp(bomb)
    message = str(caught.value)
    assert "\n" not in message and str(bomb) in message
    assert "'resources/EpsPlant.fmu' declares 4294967280 bytes; at most" in message


def test_a_member_holding_more_than_the_cap_is_stopped_while_it_is_extracted(parking_ssp, tmp_path, monkeypatch):
    monkeypatch.setattr(ssd_module, "MAX_EXTRACTED_BYTES", 200_000)  # the FMUs are larger than that together
    with pytest.raises(ConfigurationError, match="at most 200000 bytes are extracted|more than 200000 bytes"):
        read_ssp(parking_ssp)


def test_a_corrupt_member_names_the_member(parking_ssp, tmp_path):
    out = tmp_path / "corrupt.ssp"
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for info, data in _members(parking_ssp):
            archive.writestr(info.filename, data)
    raw = bytearray(out.read_bytes())
    with zipfile.ZipFile(out) as archive:
        info = archive.getinfo("resources/EpsPlant.fmu")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[start + 100:start + 400] = bytes(300)  # zeros in the deflate stream
    out.write_bytes(bytes(raw))
    with pytest.raises(ConfigurationError) as caught:
        read_ssp(out)
    message = str(caught.value)
    assert "\n" not in message and str(out) in message and "'resources/EpsPlant.fmu' is corrupt" in message


def test_a_symbolic_link_member_is_refused(parking_ssp, tmp_path):
    out = tmp_path / "link.ssp"
    with zipfile.ZipFile(out, "w") as archive:
        for info, data in _members(parking_ssp):
            if info.filename == "resources/EpsPlant.fmu":
                link = zipfile.ZipInfo(info.filename)
                link.external_attr = (stat.S_IFLNK | 0o777) << 16
                archive.writestr(link, "/etc")
            else:
                archive.writestr(info, data)
    with pytest.raises(ConfigurationError, match="'resources/EpsPlant.fmu' is a symbolic link"):
        read_ssp(out)


@pytest.mark.parametrize("version, expected", [
    ("1.0", r"resources/Driver.fmu is an FMI 1.0 FMU; only FMI 2.0 and FMI 3.0 co-simulation FMUs are supported"),
    ("3.0", r"resources/Driver.fmu is not a readable FMU"),  # an FMI 2.0 description that says 3.0
])
def test_an_fmu_of_another_fmi_version_is_named_as_such(parking_ssp, tmp_path, version, expected):
    def relabel(name, data, module):
        if name == "modelDescription.xml":
            return data.replace(b'fmiVersion="2.0"', f'fmiVersion="{version}"'.encode())
        return data

    out = _edit(parking_ssp, tmp_path / "other.ssp", fmu_edit=relabel)
    with pytest.raises(ConfigurationError, match=expected):
        read_ssp(out)


def test_an_ssp_step_beyond_the_step_limit_is_refused_before_it_runs(parking_ssp, tmp_path):
    with pytest.raises(ConfigurationError, match="at most 1e\\+08 are allowed"):
        run_ssp(parking_ssp, step=1e-300, out_dir=tmp_path / "never", quiet=True)
    assert not (tmp_path / "never").exists()


def test_an_ssp_whose_file_step_is_tiny_is_a_usage_error_naming_it(parking_ssp, tmp_path, capsys):
    from cosim.cli.main import main

    tiny = _edit(parking_ssp, tmp_path / "tiny.ssp",
                 lambda text: text.replace('baseStepSize="0.0001"', 'baseStepSize="1e-300"'))
    assert 'baseStepSize="1e-300"' in zipfile.ZipFile(tiny).read("SystemStructure.ssd").decode()
    assert main(["run", "--ssp", str(tiny), "--out", str(tmp_path / "never"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "baseStepSize in the file" in err and "at most 1e+08" in err, err
    assert not (tmp_path / "never").exists()


def test_an_ssp_whose_start_time_is_not_finite_is_refused_naming_it(parking_ssp, tmp_path):
    # startTime="nan" was blamed on stopTime ("stopTime 0.3 must be finite and after startTime").
    from cosim.ssp import read_ssp

    bad = _edit(parking_ssp, tmp_path / "nan.ssp", lambda text: text.replace('startTime="0.0"', 'startTime="nan"'))
    assert 'startTime="nan"' in zipfile.ZipFile(bad).read("SystemStructure.ssd").decode()
    with pytest.raises(ConfigurationError, match=r"ssd:DefaultExperiment startTime nan must be finite"):
        read_ssp(bad)
