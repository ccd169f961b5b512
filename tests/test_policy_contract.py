"""policy_export.contract: layouts, metadata round trip, and a ContractError naming each bad field."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy_export.contract import (
    HUMAN_ACTION,
    HUMAN_OBSERVATION_NAMES,
    HUMAN_OBSERVATIONS,
    METADATA_KEY,
    MUSCLES,
    ORTHOSIS_ACTION,
    ORTHOSIS_OBSERVATION_NAMES,
    ORTHOSIS_OBSERVATIONS,
    ContractError,
    ModelVariant,
    ObsNormalization,
    PolicyContract,
    canonical_observations,
    observation_diff,
)


def make_contract(**overrides) -> PolicyContract:
    kw = dict(
        stage="orthosis",
        observations=ORTHOSIS_OBSERVATIONS,
        action=ORTHOSIS_ACTION,
        control_period_s=0.005,
        model_variant=ModelVariant("soleus_r", 12.5, 87.5),
        training_config_sha256="a" * 64,
        source_checkpoint_sha256="b" * 64,
        library_versions={"torch": "2.13.0"},
    )
    kw.update(overrides)
    return PolicyContract(**kw)


def test_orthosis_layout_is_the_papers_eight_in_interface_order():
    assert ORTHOSIS_OBSERVATION_NAMES == (
        "ankle_angle_r", "ankle_velocity_r", "orthosis_angle", "orthosis_velocity",
        "grf_r_vertical", "grf_r_horizontal", "grf_l_vertical", "grf_l_horizontal",
    )
    assert [o.unit for o in ORTHOSIS_OBSERVATIONS] == ["rad", "rad/s", "rad", "rad/s", "BW", "BW", "BW", "BW"]


def test_human_layout_has_37_unique_observations_in_documented_blocks():
    assert len(HUMAN_OBSERVATIONS) == 37 and len(set(HUMAN_OBSERVATION_NAMES)) == 37
    assert HUMAN_OBSERVATION_NAMES[:18] == tuple(f"activation_{m}" for m in MUSCLES)
    assert [o.unit for o in HUMAN_OBSERVATIONS].count("rad") == 7
    assert [o.unit for o in HUMAN_OBSERVATIONS].count("rad/s") == 7
    assert HUMAN_OBSERVATION_NAMES[32] == "pelvis_velocity_x"
    assert HUMAN_OBSERVATION_NAMES[33:] == ORTHOSIS_OBSERVATION_NAMES[4:]
    # the ankle observations carry the same names in both stages
    assert {"ankle_angle_r", "ankle_velocity_r"} <= set(HUMAN_OBSERVATION_NAMES)
    assert HUMAN_ACTION.size == 18 and HUMAN_ACTION.element_names == MUSCLES
    assert MUSCLES.index("soleus_r") == 7
    assert canonical_observations("human") is HUMAN_OBSERVATIONS


def test_metadata_round_trip_preserves_everything():
    c = make_contract(
        obs_normalization=ObsNormalization(mean=tuple(range(8)), std=(1.5,) * 8, clip=10.0),
        extra={"untrained": True},
    )
    md = c.to_metadata()
    assert set(md) == {METADATA_KEY, "stage", "soleus_weakness_pct"}
    assert all(isinstance(v, str) for v in md.values())
    assert md["stage"] == "orthosis" and float(md["soleus_weakness_pct"]) == 87.5
    back = PolicyContract.from_metadata(md)
    assert back == c
    assert back.observation_names == ORTHOSIS_OBSERVATION_NAMES


def test_human_contract_round_trip():
    c = make_contract(stage="human", observations=HUMAN_OBSERVATIONS, action=HUMAN_ACTION,
                      model_variant=ModelVariant("soleus_r", 100.0, 0.0))
    assert PolicyContract.from_metadata(c.to_metadata()) == c


def _mutated(mutate) -> dict:
    md = make_contract().to_metadata()
    d = json.loads(md[METADATA_KEY])
    mutate(d)
    md[METADATA_KEY] = json.dumps(d)
    return md


@pytest.mark.parametrize(
    "field,mutate",
    [
        ("contract_version", lambda d: d.update(contract_version=99)),
        ("stage", lambda d: d.update(stage="robot")),
        ("observations", lambda d: d.pop("observations")),
        ("observations[3].unit", lambda d: d["observations"][3].pop("unit")),
        ("observations[1].name", lambda d: d["observations"][1].update(name=d["observations"][0]["name"])),
        ("action.size", lambda d: d["action"].update(size=0)),
        ("action.low", lambda d: d["action"].update(low=[1.0], high=[0.0])),
        ("action.high", lambda d: d["action"].update(high=[1.0, 1.0])),
        ("control_period_s", lambda d: d.update(control_period_s=-0.01)),
        ("control_period_s", lambda d: d.update(control_period_s="5ms")),
        ("model_variant.soleus_weakness_pct",
         lambda d: d["model_variant"].update(soleus_weakness_pct=50.0)),
        ("training_config_sha256", lambda d: d.update(training_config_sha256="abc")),
        ("source_checkpoint_sha256", lambda d: d.pop("source_checkpoint_sha256")),
        ("library_versions", lambda d: d.update(library_versions={})),
        ("obs_normalization.std", lambda d: d.update(obs_normalization={"mean": [0] * 8, "std": [1] * 7, "clip": 5})),
        ("obs_normalization.std", lambda d: d.update(obs_normalization={"mean": [0] * 8, "std": [0] * 8, "clip": 5})),
        ("input_name", lambda d: d.update(input_name="")),
        ("output_name", lambda d: d.update(output_name=d["input_name"])),
    ],
)
def test_invalid_field_raises_contract_error_naming_it(field, mutate):
    with pytest.raises(ContractError) as ei:
        PolicyContract.from_metadata(_mutated(mutate))
    assert ei.value.field == field
    assert f"'{field}'" in str(ei.value)


def test_missing_or_unreadable_metadata():
    with pytest.raises(ContractError, match="afo-export") as ei:
        PolicyContract.from_metadata({"stage": "orthosis"})
    assert ei.value.field == METADATA_KEY
    md = make_contract().to_metadata()
    md[METADATA_KEY] = "{not json"
    with pytest.raises(ContractError, match="not valid JSON"):
        PolicyContract.from_metadata(md)


def test_flat_keys_must_agree_with_the_contract():
    md = make_contract().to_metadata()
    md["stage"] = "human"
    with pytest.raises(ContractError) as ei:
        PolicyContract.from_metadata(md)
    assert ei.value.field == "stage"
    md = make_contract().to_metadata()
    md["soleus_weakness_pct"] = "75.0"
    with pytest.raises(ContractError) as ei:
        PolicyContract.from_metadata(md)
    assert ei.value.field == "soleus_weakness_pct"
    md = make_contract().to_metadata()
    del md["soleus_weakness_pct"]
    with pytest.raises(ContractError, match="soleus_weakness_pct"):
        PolicyContract.from_metadata(md)


def test_constructor_validates_too():
    with pytest.raises(ContractError, match="model_variant.strength_pct"):
        make_contract(model_variant=ModelVariant("soleus_r", 0.0, 87.5))
    with pytest.raises(ContractError, match="non-finite|finite"):
        make_contract(control_period_s=float("nan"))


def test_observation_diff_explains_order_and_membership():
    names = list(ORTHOSIS_OBSERVATION_NAMES)
    assert observation_diff(names, names) is None
    swapped = names[:]
    swapped[0], swapped[2] = swapped[2], swapped[0]
    msg = observation_diff(names, swapped)
    assert "different order" in msg and "index 0" in msg and "orthosis_angle" in msg
    msg = observation_diff(names, names[:7] + ["cuff_fx"])
    assert "missing ['grf_l_horizontal']" in msg and "unexpected ['cuff_fx']" in msg
    assert "expected 8 observations, artifact has 7" in observation_diff(names, names[:7])

_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    period=st.floats(min_value=1e-4, max_value=1.0, allow_nan=False),
    weakness=st.floats(min_value=0.0, max_value=99.0, allow_nan=False),
    mean=st.lists(_finite, min_size=8, max_size=8),
    std=st.lists(st.floats(min_value=1e-6, max_value=1e6), min_size=8, max_size=8),
    clip=st.floats(min_value=1e-3, max_value=100.0),
    in_graph=st.booleans(),
    extra=st.dictionaries(st.text(min_size=1, max_size=8), st.integers() | st.booleans() | st.text(max_size=8),
                          max_size=3),
)
def test_any_valid_contract_round_trips_through_metadata(period, weakness, mean, std, clip, in_graph, extra):
    c = make_contract(
        control_period_s=period,
        model_variant=ModelVariant("soleus_r", 100.0 - weakness, weakness),
        obs_normalization=ObsNormalization(tuple(mean), tuple(std), clip, in_graph),
        extra=extra,
    )
    assert PolicyContract.from_metadata(c.to_metadata()) == c
