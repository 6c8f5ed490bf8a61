"""Record loaders: every format, every bad input, with the message asserted."""

import hashlib

import numpy as np
import pytest

from tmd_bayes.physics.records import G, GroundMotion, RecordError, data_dir, load_record, named_record, resolve_record


def test_shipped_elcentro_csv(elcentro):
    assert elcentro.n == 1560
    assert elcentro.dt == 0.02
    assert elcentro.units_in == "g"
    # peak |a| = 0.3188 g; the file has it at t = 2.04 s (row "2.04,-0.31882"; shared/data's README says 2.14 s)
    i = int(np.argmax(np.abs(elcentro.acc)))
    assert elcentro.acc[i] / G == pytest.approx(-0.31882, abs=1e-12)
    assert elcentro.time[i] == pytest.approx(2.04)
    assert elcentro.sha256 == "a759038acebf32ea5ccb27b2bed6c72c31262bfdbc40ede4143d02c11beaf059"
    raw = (data_dir() / "elcentro_1940_ns_chopra.csv").read_bytes()
    assert b"\r\n" in raw and hashlib.sha256(raw).hexdigest() == elcentro.sha256


def test_shipped_peer_at2():
    r = named_record("elcentro-peer")
    assert r.n == 5372 and r.dt == 0.01 and r.units_in == "g"
    assert r.acc[0] == pytest.approx(0.9984852e-03 * G)
    assert r.acc[-1] == pytest.approx(-0.1790158e-03 * G)


def test_two_column_text_in_cm_s2(tmp_path):
    f = tmp_path / "rec.txt"
    f.write_text("# comment\n0.0 0.0\n0.01 100\n0.02 -50.5\n")
    r = load_record(f, units="cm/s2")
    assert r.dt == 0.01
    np.testing.assert_allclose(r.acc, [0.0, 1.0, -0.505])


def test_one_column_text_with_dt_in_m_s2(tmp_path):
    f = tmp_path / "rec.dat"
    f.write_text("0\n0.5\n-0.25\n1e-1\n")
    r = load_record(f, units="m/s2", dt=0.005)
    assert r.dt == 0.005 and r.n == 4
    np.testing.assert_allclose(r.acc, [0, 0.5, -0.25, 0.1])


def test_csv_with_header_and_crlf_in_g(tmp_path):
    f = tmp_path / "r.csv"
    f.write_bytes(b"time,acc (g)\r\n0,0\r\n0.02,0.1\r\n0.04,-0.2\r\n")
    r = load_record(f)
    np.testing.assert_allclose(r.acc, [0, 0.1 * G, -0.2 * G])


def test_resolve_record_by_name_and_path(tmp_path):
    assert resolve_record("elcentro").name == "elcentro"
    f = tmp_path / "x.txt"
    f.write_text("0 0\n0.1 1\n")
    assert resolve_record(str(f), units="m/s2").n == 2


def test_segment_cuts_inclusive(elcentro):
    s = elcentro.segment(1.0)
    assert s.n == 51 and s.duration == pytest.approx(1.0)


AT2_HEAD = "PEER NGA STRONG MOTION DATABASE RECORD\nevent\nACCELERATION TIME SERIES IN UNITS OF G\n"


@pytest.mark.parametrize("name, content, kwargs, message", [
    ("empty.csv", "", {}, "file is empty"),
    ("blank.txt", "   \n\n", {}, "file is empty"),
    ("nonnum.csv", "time,acc\n0,0\n0.02,abc\n", {}, "line 3: non-numeric value 'abc'"),
    ("nan.csv", "time,acc\n0,0\n0.02,nan\n", {}, "line 3: value 'nan' is NaN or inf"),
    ("inf.txt", "0 0\n0.02 inf\n", {}, "line 2: value 'inf' is NaN or inf"),
    ("irregular.csv", "t,a\n0,0\n0.02,1\n0.05,2\n0.07,3\n", {}, "irregular time step"),
    ("decreasing.txt", "0 0\n0.02 1\n0.01 2\n", {}, "time column is not increasing"),
    ("late.txt", "1 0\n1.02 1\n", {}, "time column must start at 0"),
    ("truncated.csv", "t,a\n0,0\n0.02\n", {}, "line 3: expected 2 columns, found 1"),
    ("three.txt", "0 1 2\n0.1 1 2\n", {}, "expected 1 or 2 columns, found 3"),
    ("onecol.txt", "0\n1\n2\n", {}, "one-column file needs a time step (dt)"),
    ("twocol_dt.txt", "0 0\n0.1 1\n", {"dt": 0.1}, "do not also give dt"),
    ("units.txt", "0 0\n0.1 1\n", {"units": "furlongs"}, "unknown units 'furlongs'"),
    ("single.txt", "0 0\n", {}, "at least 2 samples"),
    ("badfmt.txt", "0 0\n0.1 1\n", {"fmt": "xlsx"}, "unknown record format 'xlsx'"),
    ("npts.AT2", AT2_HEAD + "NPTS=   4, DT=   .0100 SEC\n 0.1 0.2 0.3\n", {}, "NPTS=4 but the file holds 3 values"),
    ("hdr.AT2", AT2_HEAD + "garbage\n 0.1 0.2\n", {}, "line 4: AT2 header must read"),
    ("short.AT2", "only\ntwo\n", {}, "AT2 header needs 4 lines"),
    ("units.AT2", "x\ny\nACCELERATION IN FURLONGS\nNPTS= 2, DT= .01 SEC\n1 2\n", {}, "line 3: unknown units"),
    ("nan.AT2", AT2_HEAD + "NPTS=   3, DT=   .0100 SEC\n 0.1 NaN 0.3\n", {}, "line 5: value 'NaN' is NaN or inf"),
])
def test_bad_records_give_one_line_naming_file_and_problem(tmp_path, name, content, kwargs, message):
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(RecordError) as exc:
        load_record(f, **kwargs)
    text = str(exc.value)
    assert message in text
    assert str(f) in text and "\n" not in text


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(RecordError, match="no such file"):
        load_record(tmp_path / "nope.csv")
    with pytest.raises(RecordError, match="is a folder"):
        load_record(tmp_path)


def test_unknown_named_record():
    with pytest.raises(RecordError, match="unknown record name 'kobe'"):
        named_record("kobe")


def test_ground_motion_validates_in_memory_values():
    with pytest.raises(RecordError, match="NaN or inf"):
        GroundMotion(np.array([0.0, np.nan]), 0.01)
    with pytest.raises(RecordError, match="time step must be positive"):
        GroundMotion(np.zeros(3), 0.0)
