"""Names that look alike are the same person (Unicode TR39 skeletons), invisible and control
characters are refused, and ``lecturer`` stays reserved under every disguise — in the queue
and on the lease, on a real server.

Expected collisions come from Unicode's confusables.txt itself (independent of the code):
``217C ; 006C`` (SMALL ROMAN NUMERAL FIFTY → l), ``0430 ; 0061`` (CYRILLIC а → a),
``043E ; 006F`` (CYRILLIC о → o), ``0031 ; 006C`` (DIGIT ONE → l), ``006D ; 0072 006E``
(m → rn). NFKC (UAX 15) folds ``ｂｏｂ`` (fullwidth) to ``bob``.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server

from server.classroom.names import NameError_, clean_name, name_key

LECT = {"Authorization": f"Bearer {LECTURER_TOKEN}"}


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ("\u217cecturer", "lecturer"),
        ("\u0430lice", "alice"),
        ("b\u043eb", "bob"),
        ("\u0455ara", "sara"),  # 0455 ; 0073 (CYRILLIC SMALL LETTER DZE → s)
        ("1ena", "lena"),
        ("rnary", "mary"),
        ("\uff42\uff4f\uff42", "bob"),
        ("Bob", "bob"),
        ("group  3", "group 3"),
    ],
)
def test_look_alikes_share_a_key(a: str, b: str) -> None:
    assert name_key(a) == name_key(b)


@pytest.mark.parametrize(("a", "b"), [("bob", "bab"), ("José", "Jose"), ("ann", "anne")])
def test_different_names_keep_different_keys(a: str, b: str) -> None:
    assert name_key(a) != name_key(b)


@pytest.mark.parametrize(
    "bad",
    [
        "lecturer\u200b",  # zero-width space
        "\u200b",
        "a\u200db",  # zero-width joiner
        "a\ufeffb",  # BOM
        "a\u0085b",  # C1 (NEL)
        "a\u009bb",  # C1 (CSI)
        "a\x7fb",  # DEL
        "a\u202eb",  # right-to-left override
        "a\u2066b",  # left-to-right isolate
        "   ",
        "\u3000",  # ideographic space: blank after NFKC and stripping
    ],
)
def test_invisible_and_control_characters_are_refused(bad: str) -> None:
    with pytest.raises(NameError_):
        clean_name(bad)


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_server(
        tmp_path_factory.mktemp("names"),
        viser="false",
        simulate_prewarm="false",
        lease_ttl_s="600",
        rejoin_block_s="600",
    )
    yield server
    assert server.stop() == 0, server.tail()


@pytest.fixture
def http(srv: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=srv.url, timeout=10) as client:
        yield client


@pytest.mark.parametrize(
    "name", ["lecturer\u200b", "\u217cecturer", "LECTURER", "\u200b", "a\u0085b", "a\u202eb"]
)
def test_the_server_refuses_them_in_the_queue_and_on_the_lease(
    http: httpx.Client, name: str
) -> None:
    for path in ("/api/queue", "/api/lease"):
        r = http.post(path, json={"name": name})
        assert r.status_code == 422, (path, r.text)
        assert r.json()["field"] == "name", r.text


def test_a_look_alike_cannot_take_a_second_place_or_dodge_a_block(http: httpx.Client) -> None:
    holder = http.post("/api/lease", json={"name": "Holder"})
    assert holder.status_code == 200, holder.text
    try:
        alice = http.post("/api/queue", json={"name": "alice"})
        bob = http.post("/api/queue", json={"name": "bob"})
        assert alice.status_code == bob.status_code == 200
        twin = http.post("/api/queue", json={"name": "\u0430lice"})
        assert twin.status_code == 409 and twin.json()["field"] == "name", twin.text
        r = http.post("/api/queue/remove", json={"name": "bob"}, headers=LECT)
        assert r.status_code == 200, r.text
        for disguise in ("b\u043eb", "BOB", "\uff42\uff4f\uff42"):
            r = http.post("/api/queue", json={"name": disguise})
            assert r.status_code == 403 and r.json()["code"] == "blocked", (disguise, r.text)
        leave = {"Authorization": f"Bearer {alice.json()['token']}"}
        assert http.request("DELETE", "/api/queue", headers=leave).status_code == 200
    finally:
        http.delete("/api/lease", headers=LECT)


def test_a_revoke_block_follows_the_tab_not_the_name(http: httpx.Client) -> None:
    """Issue 26: 'ana' revoked, then 'ana2' typed in the same tab was accepted. The console
    sends its tab's id (X-Flexlab-Tab); the block holds for any name from that tab."""
    tab = {"X-Flexlab-Tab": "0123456789abcdef0123456789abcdef"}
    r = http.post("/api/lease", json={"name": "ana"}, headers=tab)
    assert r.status_code == 200, r.text
    assert http.delete("/api/lease", headers=LECT).json()["released"] == "ana"  # revoked
    again = http.post("/api/queue", json={"name": "ana2"}, headers=tab)
    assert again.status_code == 403 and again.json()["code"] == "blocked", again.text
    lease = http.post("/api/lease", json={"name": "someone else"}, headers=tab)
    assert lease.status_code == 403 and lease.json()["code"] == "blocked", lease.text
    other = http.post("/api/lease", json={"name": "ana2"}, headers={"X-Flexlab-Tab": "f" * 32})
    assert other.status_code == 200, other.text  # another tab, another person
    http.delete("/api/lease", headers=LECT)
