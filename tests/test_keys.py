import pytest
from hypothesis import given
from hypothesis import strategies as st

from relay.keyexpr import intersects
from relay.keys import Keys, KeySpaceError, check_name, touches_sim

names = st.text(alphabet=st.characters(blacklist_characters="/*$?#", blacklist_categories=(
    "Zs", "Cc", "Cs", "Zl", "Zp")), min_size=1, max_size=12).filter(lambda s: s.strip() == s
                                                                     and not any(
                                                                         c.isspace() for c in s))


@pytest.mark.parametrize("prefix", ["relay", "site-a/relay"])
def test_every_key_parses_back(prefix):
    k = Keys(prefix)
    assert k.parse(k.frame("3")).kind == "frame" and k.parse(k.frame("3")).cam == "3"
    assert k.parse(k.detection("5a")).cam == "5a"
    assert k.parse(k.info("7")).kind == "info"
    p = k.parse(k.codetect("7", "8"))
    assert (p.kind, p.cam, p.cam_b) == ("codetect", "7", "8")
    assert k.parse(k.graph()).kind == "graph"
    assert k.parse(k.graph_update()).kind == "graph_update"
    e = k.parse(k.graph_edge("4", "8"))
    assert (e.kind, e.cam, e.cam_b) == ("graph_edge", "4", "8")
    for kind in ("goal", "plan", "cmd_vel", "status"):
        parsed = k.parse(getattr(k, kind)("tb2"))
        assert (parsed.kind, parsed.robot) == (kind, "tb2")
    a = k.parse(k.alive("detector", "host-1"))
    assert (a.kind, a.role, a.ident) == ("alive", "detector", "host-1")
    assert k.parse(k.stats("detector", "x")).kind == "stats"
    assert k.parse(k.sim("truth", "3")).kind == "sim"


@given(names, names)
def test_names_round_trip(cam, robot):
    k = Keys()
    assert k.parse(k.frame(cam)).cam == cam
    assert k.parse(k.cmd_vel(robot)).robot == robot


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x y", "$x", "a?b", "#"])
def test_bad_names_are_refused(bad):
    with pytest.raises(KeySpaceError):
        check_name(bad)
    with pytest.raises(KeySpaceError):
        Keys().frame(bad)


@pytest.mark.parametrize("key", ["other/cam/3/frame", "relay/cam/3", "relay/cam/3/frame/x",
                                 "relay/robot/r/unknown", "relay/sim", "relay//frame", 42])
def test_foreign_keys_do_not_parse(key):
    with pytest.raises(KeySpaceError):
        Keys().parse(key)


def test_bad_prefix_is_refused():
    with pytest.raises(KeySpaceError):
        Keys("relay/*")
    with pytest.raises(KeySpaceError):
        Keys("")


def test_wildcards_match_what_they_should():
    k = Keys()
    assert intersects(k.frame(), k.frame("3"))
    assert not intersects(k.frame(), k.detection("3"))
    assert intersects(k.alive_all(), k.alive("detector", "1"))
    assert intersects("relay/**", "relay")
    assert intersects("a/**/c", "a/c") and intersects("a/**/c", "a/b/b/c")
    assert not intersects("a/*", "a") and not intersects("a/*/c", "a/c")
    assert intersects("a/*/c", "a/**")


def test_sim_guard():
    k = Keys()
    assert touches_sim(k.sim())
    assert touches_sim("relay/**")
    assert touches_sim("relay/*/truth")
    assert not touches_sim(k.frame())
    assert not touches_sim(k.cmd_vel())
    assert not touches_sim("relay/cam/**")
    assert touches_sim("site/relay/sim/x", prefix="site/relay")
