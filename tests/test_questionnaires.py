"""Reading, validating and writing ratings.csv and subjects.csv."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scpipeline.contract import questionnaire
from scpipeline.ingest import questionnaires as q
from scpipeline.synth import csvfiles
from scpipeline.synth import population as pop

HEADER = "subject_id,episode_id,safe,comfortable,worried,satisfied,relaxed,confused,calm,happy"
SCHEMA_DIR = Path(__file__).resolve().parents[1] / "data_schema" / "csv"


def _ratings_frame(n: int = 30, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    data: dict[str, object] = {
        "subject_id": pd.array([f"S{1 + i % 24:02d}" for i in range(n)], dtype="str"),
        "episode_id": pd.array([f"S{1 + i % 24:02d}-E{i:03d}" for i in range(n)], dtype="str"),
    }
    for item in questionnaire.ITEMS:
        data[item] = rng.integers(0, 11, n).astype(np.int64)
    return pd.DataFrame(data)


def _write(tmp_path: Path, name: str, text: str, encoding: str = "utf-8") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode(encoding))
    return path


def _rows(*lines: str) -> str:
    return "\n".join(lines) + "\n"


def _one(problems: list[q.CsvProblem]) -> q.CsvProblem:
    assert len(problems) == 1, [str(p) for p in problems]
    return problems[0]


# ----------------------------------------------------------------------------- round trips


def test_ratings_round_trip_and_writer_bytes(tmp_path: Path) -> None:
    df = _ratings_frame()
    path = tmp_path / "ratings.csv"
    csvfiles.write_ratings_csv(df, path)
    raw = path.read_bytes()
    assert not raw.startswith(b"\xef\xbb\xbf") and b"\r" not in raw
    assert raw.decode("utf-8").splitlines()[0] == HEADER
    back, problems = q.read_ratings(path)
    assert problems == []
    pd.testing.assert_frame_equal(back, df)
    assert back.attrs["encoding"] == "utf-8" and back.attrs["separator"] == ","
    csvfiles.write_ratings_csv(df, tmp_path / "again.csv")
    assert (tmp_path / "again.csv").read_bytes() == raw  # deterministic


def test_writer_puts_known_columns_first_and_rejects_bad_scores(tmp_path: Path) -> None:
    df = _ratings_frame(3)
    shuffled = df[["happy", "episode_id", *df.columns[2:9], "subject_id"]].assign(note="x")
    csvfiles.write_ratings_csv(shuffled, tmp_path / "r.csv")
    first = (tmp_path / "r.csv").read_text(encoding="utf-8").splitlines()[0]
    assert first == HEADER + ",note"
    with pytest.raises(ValueError, match="worried"):
        csvfiles.write_ratings_csv(df.assign(worried=11), tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="safe"):
        csvfiles.write_ratings_csv(df.assign(safe=2.5), tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="calm"):
        csvfiles.write_ratings_csv(df.drop(columns="calm"), tmp_path / "bad.csv")


def test_subjects_round_trip_with_derived_group(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    frame = pop.subjects_frame(pop.draw_population(rng), rng)
    path = tmp_path / "subjects.csv"
    csvfiles.write_subjects_csv(frame, path)
    back, problems = q.read_subjects(path)
    assert problems == []
    expected = frame.assign(group=questionnaire.derive_group(frame))
    pd.testing.assert_frame_equal(back, expected)
    assert back.attrs["group_source"] == "derived"
    # a frame that carries its own group keeps it, even against the thresholds
    own = expected.assign(group=["A"] * len(expected))
    csvfiles.write_subjects_csv(own, path)
    back_own, problems = q.read_subjects(path)
    assert problems == []
    assert back_own["group"].tolist() == ["A"] * len(expected)
    assert back_own.attrs["group_source"] == "file"


# ----------------------------------------------------------------------------- encodings


def test_bom_gbk_semicolon_tab_and_crlf_read_the_same(tmp_path: Path) -> None:
    lines = [
        HEADER + ",note",
        "S01,E01,7,8,2,7,6,1,8,7,平稳通过",
        "S02,E02,3,4,8,3,2,7,3,2,差点撞上",
    ]
    text = _rows(*lines)
    reference, problems = q.read_ratings(_write(tmp_path, "ref.csv", text))
    assert problems == []
    assert reference["note"].tolist() == ["平稳通过", "差点撞上"]
    assert reference["worried"].tolist() == [2, 8]

    variants = {
        "bom.csv": (text, "utf-8-sig", "utf-8-sig", ","),
        "gbk.csv": (text, "gbk", "gbk", ","),
        "semi.csv": (text.replace(",", ";"), "utf-8", "utf-8", ";"),
        "tab.tsv": (text.replace(",", "\t"), "utf-8", "utf-8", "\t"),
        "gbk_semi_crlf.csv": (text.replace(",", ";").replace("\n", "\r\n"), "gbk", "gbk", ";"),
        "utf16.txt": (text.replace(",", "\t"), "utf-16", "utf-16", "\t"),
    }
    for name, (body, encoding, reported, sep) in variants.items():
        df, problems = q.read_ratings(_write(tmp_path, name, body, encoding))
        assert problems == [], name
        pd.testing.assert_frame_equal(df, reference, obj=name)
        assert df.attrs["encoding"] == reported, name
        assert df.attrs["separator"] == sep, name


def test_gbk_subjects_with_chinese_sex_and_extra_column(tmp_path: Path) -> None:
    text = _rows(
        "subject_id;driving_ability;aggressive_style;anger_proneness;careless_driving;sex;备注",
        "S01;7;2;3;2;男;老司机",
        "S02;3;2;3;2;女;新手",
    )
    df, problems = q.read_subjects(_write(tmp_path, "subjects.csv", text, "gbk"))
    assert problems == []
    assert df.attrs["encoding"] == "gbk"
    assert df["sex"].tolist() == ["M", "F"]
    assert df["备注"].tolist() == ["老司机", "新手"]
    assert df["group"].tolist() == ["B", "A"]  # S02: driving ability 3 <= 4
    assert df["age"].isna().all()


def test_header_names_are_forgiving_and_q_aliases_work(tmp_path: Path) -> None:
    text = _rows(
        " Subject ID ,Episode-ID,Q1,q2,Q3,q4,q5,q6,q7,q8,",
        "S01,E01,7,8,2,7,6,1,8,7,",
        "",
    )
    df, problems = q.read_ratings(_write(tmp_path, "r.csv", text))
    assert problems == []
    assert list(df.columns) == [
        "subject_id",
        "episode_id",
        *questionnaire.ITEMS,
    ]  # empty column dropped
    assert df.iloc[0][list(questionnaire.ITEMS)].tolist() == [7, 8, 2, 7, 6, 1, 8, 7]


# ----------------------------------------------------------------------------- problems


def test_out_of_range_score_message_and_row_numbers(tmp_path: Path) -> None:
    good = "S01,E{:02d},5,5,5,5,5,5,5,5"
    lines = [HEADER] + [good.format(i) for i in range(2, 7)] + ["S01,E07,5,5,11,5,5,5,5,5"]
    df, problems = q.read_ratings(_write(tmp_path, "ratings.csv", _rows(*lines)))
    p = _one(problems)
    assert (p.file, p.row, p.column) == ("ratings.csv", 7, "worried")
    assert str(p) == "ratings.csv, row 7, column 'worried': '11' is not an integer score 0-10"
    assert len(df) == 5 and "E07" not in df["episode_id"].tolist()


@pytest.mark.parametrize("cell", ["7.5", "abc", "-1", "1e1", "½"])
def test_non_integer_scores_are_reported(tmp_path: Path, cell: str) -> None:
    text = _rows(HEADER, f"S01,E01,5,5,5,5,5,5,{cell},5", "S01,E02,5,5,5,5,5,5,7.0,5")
    df, problems = q.read_ratings(_write(tmp_path, "r.csv", text))
    p = _one(problems)
    assert (p.row, p.column) == (2, "calm")
    assert p.reason == f"'{cell}' is not an integer score 0-10"
    assert df["calm"].tolist() == [7]  # "7.0" is the integer 7


def test_empty_cells_and_short_rows_are_reported(tmp_path: Path) -> None:
    text = _rows(HEADER, "S01,E01,5,5,5,,5,5,5,5", " ,E02,5,5,5,5,5,5,5,5", "S01,E03,5,5")
    df, problems = q.read_ratings(_write(tmp_path, "r.csv", text))
    where = [(p.row, p.column, p.reason) for p in problems]
    assert (2, "satisfied", "empty cell") in where
    assert (3, "subject_id", "empty cell") in where
    assert [(r, c) for r, c, _ in where if r == 4] == [(4, c) for c in questionnaire.ITEMS[2:]]
    assert len(df) == 0


def test_blank_lines_count_as_spreadsheet_rows(tmp_path: Path) -> None:
    text = _rows(HEADER, "S01,E01,5,5,5,5,5,5,5,5", "", ",,,,,,,,,", "S01,E04,5,5,5,5,5,5,5,99")
    df, problems = q.read_ratings(_write(tmp_path, "r.csv", text))
    p = _one(problems)
    assert (p.row, p.column) == (5, "happy")
    assert len(df) == 1


def test_surplus_cells_are_reported(tmp_path: Path) -> None:
    text = _rows(HEADER, "S01,E01,5,5,5,5,5,5,5,5,oops", "S01,E02,5,5,5,5,5,5,5,5,,")
    df, problems = q.read_ratings(_write(tmp_path, "r.csv", text))
    p = _one(problems)
    assert (p.row, p.column) == (2, None)
    assert "header only 10 columns" in p.reason
    assert df["episode_id"].tolist() == ["E02"]


def test_missing_and_doubled_columns(tmp_path: Path) -> None:
    text = _rows(HEADER.replace(",confused", "").replace(",happy", ""), "S01,E01,5,5,5,5,5,5")
    df, problems = q.read_ratings(_write(tmp_path, "ratings.csv", text))
    assert [(p.row, p.column) for p in problems] == [(None, "confused"), (None, "happy")]
    assert str(problems[0]) == "ratings.csv, column 'confused': required column is missing"
    assert df.empty and list(df.columns) == list(questionnaire.RATINGS_COLUMNS)

    text = _rows(HEADER + ",q1", "S01,E01,5,5,5,5,5,5,5,5,6")
    df, problems = q.read_ratings(_write(tmp_path, "ratings.csv", text))
    p = _one(problems)
    assert p.column == "q1" and "'safe' appears twice" in p.reason
    assert df.empty


def test_unknown_subjects_and_episodes(tmp_path: Path) -> None:
    text = _rows(
        HEADER, "S01,E01,5,5,5,5,5,5,5,5", "S99,E02,5,5,5,5,5,5,5,5", "S01,E77,5,5,5,5,5,5,5,5"
    )
    path = _write(tmp_path, "r.csv", text)
    df, problems = q.read_ratings(path)
    assert problems == [] and len(df) == 3  # nothing to check against
    df, problems = q.read_ratings(path, known_subjects={"S01"}, known_episodes=["E01", "E02"])
    assert [(p.row, p.column, p.reason) for p in problems] == [
        (3, "subject_id", "unknown subject 'S99'"),
        (4, "episode_id", "unknown episode 'E77'"),
    ]
    assert df["episode_id"].tolist() == ["E01"]


def test_duplicate_ratings_name_both_rows(tmp_path: Path) -> None:
    text = _rows(
        HEADER,
        "S01,E01,5,5,5,5,5,5,5,5",
        "S01,E02,5,5,5,5,5,5,5,5",
        "S02,E01,5,5,5,5,5,5,5,5",  # same episode id, another subject: fine
        "S01,E01,6,5,5,5,5,5,5,5",
    )
    df, problems = q.read_ratings(_write(tmp_path, "r.csv", text))
    p = _one(problems)
    assert p.row == 5 and p.column is None
    assert "rows 2 and 5" in p.reason and "'S01', 'E01'" in p.reason
    assert sorted(zip(df["subject_id"], df["episode_id"], strict=True)) == [
        ("S01", "E02"),
        ("S02", "E01"),
    ]


def test_subjects_problems(tmp_path: Path) -> None:
    head = (
        "subject_id,age,sex,years_licensed,"
        "driving_ability,aggressive_style,anger_proneness,careless_driving,group"
    )
    text = _rows(
        head,
        "S01,24,M,5,7,2,3,2,b",
        "S02,240,M,5,7,2,3,2,B",
        "S03,24,?,5,7,2,3,2,B",
        "S04,24,F,30,7,2,3,2,B",
        "S05,24,F,3,7,2,3,2,C",
        "S06,,,,7,2,3,,A",
        "S01,25,M,5,7,2,3,2,A",
        "S07,,,,7,2,3,2,",
    )
    df, problems = q.read_subjects(_write(tmp_path, "subjects.csv", text))
    where = [(p.row, p.column) for p in problems]
    assert where == [
        (3, "age"),
        (4, "sex"),
        (5, "years_licensed"),
        (6, "group"),
        (7, "careless_driving"),
        (8, None),
        (9, "group"),
    ]
    assert "rows 2 and 8" in problems[5].reason
    assert problems[6].reason == "empty cell"
    assert df.empty  # S01 twice: both rows out; every other row has a problem


def test_subjects_missing_required_column(tmp_path: Path) -> None:
    text = _rows("subject_id,driving_ability,aggressive_style,anger_proneness", "S01,5,5,5")
    df, problems = q.read_subjects(_write(tmp_path, "subjects.csv", text))
    p = _one(problems)
    assert (p.row, p.column) == (None, "careless_driving")
    assert df.empty and "group" in df.columns


# ----------------------------------------------------------------------------- garbage


@pytest.mark.parametrize(
    "payload",
    [
        b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x10",
        b"PK\x03\x04\x14\x00\x00\x00\x08\x00",
        bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
        b"\xff\xd8\xff\xe0 not really text \x80\x81\xfe",
        b"",
        b"\n\n  \n",
        b"Dear colleague, please find attached the results.\nBest regards\n",
        b"\x01\x02\x03 header?\n",
    ],
)
def test_unreadable_files_give_one_problem(tmp_path: Path, payload: bytes) -> None:
    path = tmp_path / "ratings.csv"
    path.write_bytes(payload)
    for reader in (q.read_ratings, q.read_subjects):
        df, problems = reader(path)
        p = _one(problems)
        assert p.row is None and p.column is None and p.reason
        assert df.empty


def test_missing_file_is_a_problem_not_a_traceback(tmp_path: Path) -> None:
    df, problems = q.read_ratings(tmp_path / "nope.csv")
    p = _one(problems)
    assert p.file == "nope.csv" and "cannot read" in p.reason
    assert df.empty


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(payload=st.binary(max_size=600))
def test_any_bytes_never_raise(tmp_path: Path, payload: bytes) -> None:
    path = tmp_path / "x.csv"
    path.write_bytes(HEADER.encode() + b"\n" + payload)
    df, problems = q.read_ratings(path)
    assert isinstance(df, pd.DataFrame)
    assert all(isinstance(p, q.CsvProblem) for p in problems)
    for item in questionnaire.ITEMS:
        assert df[item].between(0, 10).all()


# ----------------------------------------------------------------------------- schemas


def test_schemas_match_the_reader() -> None:
    r = json.loads((SCHEMA_DIR / "ratings.schema.json").read_text(encoding="utf-8"))
    s = json.loads((SCHEMA_DIR / "subjects.schema.json").read_text(encoding="utf-8"))
    assert tuple(c["name"] for c in r["columns"]) == questionnaire.RATINGS_COLUMNS
    assert all(c["required"] for c in r["columns"])
    assert {c["name"] for c in r["columns"] if c.get("keying") == "negative"} == set(
        questionnaire.NEGATIVE_ITEMS
    )
    assert (
        tuple(c["name"] for c in s["columns"] if c["required"]) == questionnaire.SUBJECTS_REQUIRED
    )
    assert (
        tuple(c["name"] for c in s["columns"] if not c["required"])
        == questionnaire.SUBJECTS_OPTIONAL
    )
    for c in r["columns"][2:]:
        assert (c["minimum"], c["maximum"], c["type"]) == (0, 10, "integer")
