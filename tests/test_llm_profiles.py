"""LLM profiles: the TOML file, its validation, the default profile, what a solve with a profile sends where,
GET /llm/profiles and the 422 for an unknown name."""

from __future__ import annotations

import textwrap

import pytest
from openai_server import OpenAIServer
from test_api import error_locs
from test_llm_planner import INSTANCE, VALID, problem

from app.cli import EXIT_FELL_SHORT, main
from app.core.loop.planner import PlannerFailure
from app.core.models import LLMSettings, SolveConfig
from app.llm.planner import LLMPlanner, make_planner
from app.llm.profiles import ProfileError, check_solve_profile, load_profiles, read_environment, read_profiles_file

TWO_PROFILES = """
[profiles.alpha]
kind = "openai"
base_url = "{alpha}"
model = "alpha-model"
api_key_env = "ALPHA_KEY"
temperature = 0.5
price_input_per_mtok = 2.0
price_output_per_mtok = 8.0
max_in_flight = 3

[profiles.beta]
base_url = "{beta}"
model = "beta-model"
"""


def write(tmp_path, text: str) -> str:
    path = tmp_path / "profiles.toml"
    path.write_text(textwrap.dedent(text))
    return str(path)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[profiles.a]\nkind = 'openai'\n", "profile 'a': field 'model': is required"),
        ("[profiles.a]\nmodel = 'm'\ncolour = 'red'\n", "profile 'a': field 'colour': is not a profile field"),
        ("[profiles.a]\nmodel = 'm'\ntemperature = 9\n", "profile 'a': field 'temperature': "),
        ("[profiles.a]\nkind = 'azure'\nmodel = 'm'\nbase_url = 'https://x'\n", "profile 'a': field 'api_version'"),
        ("[profiles.a]\nmodel = 'm'\nprice_input_per_mtok = 1\n", "profile 'a': field 'price_output_per_mtok'"),
        ("[profiles.a]\nmodel = 'm'\napi_key_env = 'not a name'\n", "profile 'a': field 'api_key_env'"),
        ("[profiles.a\nmodel = 'm'\n", "not valid TOML"),
        ("title = 'x'\n", "no [profiles.NAME] table"),
    ],
)
def test_a_bad_file_is_one_line_naming_file_profile_and_field(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ProfileError) as caught:
        read_profiles_file(path)
    assert str(caught.value).startswith(path) and message in str(caught.value)
    assert "\n" not in str(caught.value)


def test_serve_and_worker_stop_at_start_on_a_bad_file(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", write(tmp_path, "[profiles.a]\nkind = 'openai'\n"))
    for command in ("serve", "worker"):
        assert main([command]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "profiles.toml: profile 'a': field 'model': is required" in err


def test_without_a_file_the_variables_make_the_default_profile(monkeypatch):
    monkeypatch.delenv("TENSORCOORD_LLM_PROFILES", raising=False)
    monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "env-model")
    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")
    profiles = load_profiles()
    assert profiles.names == ["default"] and profiles.source is None
    default = profiles.default
    assert (default.kind, default.model, default.base_url, default.prices) == (
        "openai",
        "env-model",
        "http://127.0.0.1:9/v1",
        None,
    )
    assert check_solve_profile("openai", None) == "openai"
    assert check_solve_profile("builtin", "default") == "openai"
    with pytest.raises(KeyError, match="unknown profile 'gpt'; the profiles are: default"):
        check_solve_profile("builtin", "gpt")


async def test_each_profile_reaches_its_own_endpoint_with_its_own_key_and_settings(tmp_path, monkeypatch):
    with OpenAIServer(lambda request: VALID) as alpha, OpenAIServer(lambda request: VALID) as beta:
        path = write(tmp_path, TWO_PROFILES.format(alpha=alpha.base_url, beta=beta.base_url))
        monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", path)
        monkeypatch.setenv("ALPHA_KEY", "alpha-secret")
        monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")  # replaced by the profiles' endpoints
        monkeypatch.setenv("OPENAI_API_KEY", "global-secret")
        monkeypatch.setenv("TENSORCOORD_LLM_MODEL", "global-model")
        monkeypatch.setenv("TENSORCOORD_LLM_TEMPERATURE", "1.5")
        for name in ("alpha", "beta"):
            config = SolveConfig(planner="openai", llm=LLMSettings(profile=name, retries=0))
            planner = make_planner(config, read_environment(str(tmp_path)))
            assert isinstance(planner, LLMPlanner) and planner.profile == name
            try:
                assert (await planner.plan(problem())).call.valid
            finally:
                await planner.aclose()
        (sent_alpha,), (sent_beta,) = alpha.requests, beta.requests
        assert (sent_alpha["model"], sent_alpha["temperature"]) == ("alpha-model", 0.5)
        assert (sent_beta["model"], sent_beta["temperature"]) == ("beta-model", 0.2)  # the default, not 1.5
        assert alpha.headers[0]["authorization"] == "Bearer alpha-secret"
        assert "global-secret" not in beta.headers[0]["authorization"]
        assert (tmp_path / "profile-alpha").is_dir()  # each profile its own request budget


def test_a_missing_key_is_an_error_naming_its_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", write(tmp_path, TWO_PROFILES.format(alpha="http://a", beta="b")))
    monkeypatch.delenv("ALPHA_KEY", raising=False)
    with pytest.raises(PlannerFailure, match="^profile 'alpha': the variable ALPHA_KEY that holds its key is not set$"):
        make_planner(SolveConfig(llm=LLMSettings(profile="alpha")))


def test_the_file_decides_the_kind_and_the_default(tmp_path, monkeypatch):
    path = write(tmp_path, TWO_PROFILES.format(alpha="http://a", beta="http://b"))
    monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", path)
    assert load_profiles().default.name == "alpha"  # no profile named default: the first
    assert check_solve_profile("builtin", "beta") == "openai"
    assert check_solve_profile("builtin", None) == "builtin"
    with pytest.raises(ValueError, match="planner 'azure' does not match profile 'alpha'"):
        check_solve_profile("azure", None)


async def test_profiles_are_listed_without_keys_and_unknown_names_are_422(client, tmp_path, monkeypatch):
    path = write(tmp_path, TWO_PROFILES.format(alpha="http://127.0.0.1:9/v1", beta="http://127.0.0.1:8/v1"))
    monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", path)
    monkeypatch.setenv("ALPHA_KEY", "alpha-secret")
    listed = await client.get("/llm/profiles")
    assert listed.status_code == 200
    body = listed.json()
    assert "alpha-secret" not in listed.text and "ALPHA_KEY" not in listed.text
    assert (body["default"], body["source"]) == ("alpha", "file")
    alpha = body["data"][0]
    assert (alpha["name"], alpha["model"], alpha["price_input_per_mtok"], alpha["max_in_flight"]) == (
        "alpha",
        "alpha-model",
        2.0,
        3,
    )
    refused = await client.post("/solve", json={"instance": INSTANCE.to_json(), "config": {"llm": {"profile": "x"}}})
    assert refused.status_code == 422 and error_locs(refused) == [["body", "config", "llm", "profile"]]
    assert "the profiles are: alpha, beta" in refused.json()["detail"][0]["msg"]
    queued = await client.post(
        "/solve", json={"instance": INSTANCE.to_json(), "config": {"max_iterations": 1, "llm": {"profile": "beta"}}}
    )
    assert queued.status_code == 202
    job = (await client.get(f"/jobs/{queued.json()['job_id']}")).json()
    assert job["config"]["planner"] == "openai" and job["config"]["llm"]["profile"] == "beta"
    await client.post(f"/jobs/{job['id']}/cancel")


# ---------------------------------------------------------------- cost

PRICED = """
[profiles.priced]
base_url = "{url}"
model = "priced-model"
price_input_per_mtok = 2.0
price_cached_input_per_mtok = 0.5
price_output_per_mtok = 8.0

[profiles.free]
base_url = "{url}"
model = "free-model"
"""
# One request of the test server: 10 prompt tokens of which 4 cached, 5 completion tokens.
REQUEST_COST = (6 * 2.0 + 4 * 0.5 + 5 * 8.0) / 1e6


def test_cost_is_uncached_input_plus_cached_input_plus_output():
    from app.llm.profiles import Prices

    prices = Prices(input_per_mtok=2.0, output_per_mtok=8.0, cached_input_per_mtok=0.5)
    assert prices.cost_usd(10, 5, 4) == pytest.approx(REQUEST_COST)
    assert Prices(input_per_mtok=2.0, output_per_mtok=8.0).cost_usd(10, 5, 4) == pytest.approx(60 / 1e6)
    assert prices.cost_usd(1_000_000, 0) == pytest.approx(2.0)


async def test_a_solve_counts_its_cost_per_call_iteration_and_job(client, tmp_path, monkeypatch):
    """Every answer is no plan: each agent's call is two requests (the follow-up), each priced as its tokens."""
    from conftest import wait_for_job
    from openai_server import Reply

    with OpenAIServer(lambda request: Reply(content="no plan here", cached_tokens=4)) as server:
        monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", write(tmp_path, PRICED.format(url=server.base_url)))
        jobs = {}
        for name in ("priced", "free"):
            config = {"max_iterations": 1, "repair": "none", "llm": {"profile": name, "retries": 0}}
            accepted = await client.post("/solve", json={"instance": INSTANCE.to_json(), "config": config})
            jobs[name] = await wait_for_job(client, accepted.json()["job_id"])
        priced, free = jobs["priced"], jobs["free"]
        assert priced["status"] == "succeeded", priced["error"]
        assert priced["usage"]["cost_usd"] == pytest.approx(2 * 2 * REQUEST_COST)
        assert free["usage"]["cost_usd"] is None and free["usage"]["prompt_tokens"] == 2 * 2 * 10
        summary = (await client.get(f"/jobs/{priced['id']}/iterations")).json()["data"][0]
        assert summary["cost_usd"] == pytest.approx(4 * REQUEST_COST)
        calls = (await client.get(f"/jobs/{priced['id']}/iterations/1/planner-calls")).json()["data"]
        assert [(c["profile"], c["cached_tokens"]) for c in calls] == [("priced", 8), ("priced", 8)]
        assert all(c["cost_usd"] == pytest.approx(2 * REQUEST_COST) for c in calls)
        metrics = (await client.get("/metrics")).text
        assert 'tensorcoord_llm_profile_cost_usd_total{profile="priced"}' in metrics
        line = next(
            x for x in metrics.splitlines() if x.startswith('tensorcoord_llm_profile_cost_usd_total{profile="priced"}')
        )
        assert float(line.split()[-1]) == pytest.approx(4 * REQUEST_COST)
        assert 'tensorcoord_llm_profile_calls_total{profile="free"} 2.0' in metrics


# ---------------------------------------------------------------- the CLI


def test_cli_solve_with_a_profile_prints_its_usage_and_cost(tmp_path, monkeypatch, capsys):
    from openai_server import Reply

    with OpenAIServer(lambda request: Reply(content="no plan here", cached_tokens=4)) as server:
        monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", write(tmp_path, PRICED.format(url=server.base_url)))
        code = main(["solve", "--preset", "easy", "--profile", "priced", "--iterations", "1", "--repair", "none"])
        out = capsys.readouterr().out
    # 2 agents, each answered twice; their fallback plans (wait) leave the tasks undone
    assert code == EXIT_FELL_SHORT and len(server.requests) == 4
    cost = 4 * REQUEST_COST
    assert f"LLM usage (profile priced): 2 calls, 40 prompt + 20 completion tokens, cost ${cost:.6f}" in out
    assert main(["solve", "--preset", "easy", "--profile", "nope"]) == 2
    assert "--profile: unknown profile 'nope'; the profiles are: priced, free" in capsys.readouterr().err


def test_bench_paper_refuses_an_unknown_profile_before_running(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TENSORCOORD_LLM_PROFILES", write(tmp_path, PRICED.format(url="http://127.0.0.1:9/v1")))
    assert main(["bench", "paper", "--profile", "priced", "--profile", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown profile 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "profile-priced").exists()
