"""Key expressions of the wire contract."""

import pytest

from koi.proto import Keys


def test_fish_and_service_keys():
    k = Keys()
    assert k.fish("fish1", "pose") == "koi/fish1/pose"
    assert k.token("sim", "a-1") == "koi/svc/sim/a-1"
    assert k.info("sim", "a-1") == "koi/svc/sim/a-1/info"
    assert k.infos("guidance") == "koi/svc/guidance/*/info"
    assert k.all_infos == "koi/svc/*/*/info" and Keys("lab/a").all_infos == "lab/a/svc/*/*/info"
    assert Keys("lab/tank2").fish("f", "action") == "lab/tank2/f/action"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "f$", "x?", " f"])
def test_bad_chunks_are_refused(bad):
    with pytest.raises(ValueError):
        Keys().fish(bad, "pose")


def test_topic_of():
    k = Keys()
    assert k.topic_of("koi/fish1/obs") == "obs"
    assert k.topic_of("koi/svc/sim/a/info") == "info"
    assert k.topic_of("other/fish1/obs") is None
    with pytest.raises(ValueError):
        k.fish("fish1", "nope")
