"""The dashboard in a real browser: Debian's headless Chromium driven by Selenium through
/usr/bin/chromedriver, against the service over real HTTP with auth on. The page signs in
with an admin token, submits a job from its form, shows it progressing to succeeded, says
which field of a refused form is wrong and why, cancels another job from its button, and
draws dataset, model and study pages. Screenshots are saved under test-artifacts/ for people
to look at."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
import uvicorn
from selenium import webdriver
from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException
from selenium.webdriver.chrome.service import Service as DriverService
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select, WebDriverWait

from api.app import create_app
from services.service import ServiceSettings, SynthesisService

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1400,1000",
]


@pytest.fixture(scope="module")
def server(ray_cluster, tmp_path_factory):
    data = tmp_path_factory.mktemp("dashboard")
    service = SynthesisService(ServiceSettings(data_dir=data, max_in_flight=2))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(
        uvicorn.Config(create_app(service=service, auth_required=True), port=port, log_level="warning")
    )
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            httpx.get(f"{base}/api/v1/health")
            break
        except httpx.HTTPError:
            time.sleep(0.05)
    _, admin = service.tokens.create("admin", "dashboard-test")
    yield base, service, admin
    srv.should_exit = True
    thread.join(10)
    service.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not (shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER)):
        pytest.fail("Debian's chromium and chromium-driver are needed: apt-get install chromium chromium-driver")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in [*FLAGS, f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=DriverService(executable_path=CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    ARTIFACTS.mkdir(exist_ok=True)
    yield driver
    driver.quit()


def wait_until(driver, predicate, timeout: float = 180.0, what: str = "condition"):
    # the page re-renders on every poll: an element read a moment ago may be gone, so try again
    ignored = (NoSuchElementException, StaleElementReferenceException)
    return WebDriverWait(driver, timeout, poll_frequency=0.25, ignored_exceptions=ignored).until(
        lambda d: predicate(d), message=f"timed out waiting for {what}"
    )


def header_state(driver) -> str:
    return driver.find_element(By.CSS_SELECTOR, "#view h2 .state").text


def sign_in(driver, base: str, token: str) -> None:
    driver.get(f"{base}/#/jobs")
    wait_until(driver, lambda d: d.find_element(By.ID, "auth").is_displayed(), 30, "the sign-in form")
    field = driver.find_element(By.ID, "token-input")
    field.clear()
    field.send_keys(token)
    driver.find_element(By.CSS_SELECTOR, "#token-form button").click()
    wait_until(driver, lambda d: d.find_elements(By.ID, "job-form"), 30, "the job form after sign-in")


def test_wrong_token_is_refused_on_the_page(server, browser):
    base, _, _ = server
    sign_in_page = f"{base}/#/studies"
    browser.get(sign_in_page)
    browser.execute_script("sessionStorage.clear()")
    browser.refresh()
    wait_until(browser, lambda d: d.find_element(By.ID, "auth").is_displayed(), 30, "the sign-in form")
    browser.find_element(By.ID, "token-input").send_keys("not-a-token")
    browser.find_element(By.CSS_SELECTOR, "#token-form button").click()
    wait_until(browser, lambda d: "refused" in d.find_element(By.ID, "error").text, 30, "the refusal")
    assert browser.find_element(By.ID, "auth").is_displayed()


def test_submit_from_the_page_watch_it_succeed_and_browse_its_dataset(server, browser):
    base, service, admin = server
    sign_in(browser, base, admin)
    form = browser.find_element(By.ID, "job-form")
    Select(form.find_element(By.NAME, "system")).select_by_value("cartpole")
    for name, value in {"samples": "16", "shard_size": "4", "seed": "3"}.items():
        field = form.find_element(By.NAME, name)
        field.clear()
        field.send_keys(value)
    form.find_element(By.CSS_SELECTOR, "button[type=submit]").click()
    wait_until(browser, lambda d: "#/jobs/" in d.current_url, 30, "the job page")
    job_id = browser.current_url.rsplit("/", 1)[1]
    assert service.jobs.get_job(job_id).samples == 16  # the page's form reached the durable store
    seen = set()

    def finished(d) -> bool:
        seen.add(header_state(d))
        return seen & {"succeeded", "failed"}

    wait_until(browser, finished, what="the job to finish on the page")
    assert "succeeded" in seen, seen
    assert seen & {"queued", "running"}, f"the page never showed the job in progress: {seen}"

    def four_succeeded_shards(d) -> bool:
        rows = d.find_elements(By.CSS_SELECTOR, "#shards-table tbody tr")
        return len(rows) == 4 and all(r.find_element(By.CSS_SELECTOR, ".state").text == "succeeded" for r in rows)

    wait_until(browser, four_succeeded_shards, 30, "the four shards shown as succeeded")

    def sixteen_samples_by_status(d) -> bool:
        rows = d.find_elements(By.CSS_SELECTOR, "#status-table tbody tr")
        return sum(int(r.find_elements(By.TAG_NAME, "td")[1].text) for r in rows) == 16

    wait_until(browser, sixteen_samples_by_status, 30, "the sixteen samples in the status table")
    wait_until(browser, lambda d: not d.find_element(By.ID, "cancel-job").is_enabled(), 30, "a disabled cancel")
    browser.save_screenshot(str(ARTIFACTS / "dashboard-job.png"))

    browser.get(f"{base}/#/jobs")
    bar = f"tr[data-job='{job_id}'] .bar"
    wait_until(
        browser,
        lambda d: d.find_element(By.CSS_SELECTOR, bar).get_attribute("data-done") == "16",
        30,
        "the job's full bar in the jobs list",
    )

    browser.get(f"{base}/#/datasets/{job_id}")
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#state-histograms svg"), 30, "the histograms")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#state-histograms .chart")) == 4  # x, θ, ẋ, θ̇
    assert browser.find_elements(By.CSS_SELECTOR, "#state-histograms rect")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#solve-histograms .chart")) == 2
    browser.save_screenshot(str(ARTIFACTS / "dashboard-dataset.png"))


def test_a_refused_form_says_which_field_and_why(server, browser):
    """The browser lets these values through (the inputs have no maximum); the service's 422
    names the field and the reason, and that is what the person reads."""
    base, service, admin = server
    browser.get(f"{base}/#/jobs")
    browser.execute_script("sessionStorage.setItem('paampc-token', arguments[0])", admin)
    browser.refresh()
    form = wait_until(browser, lambda d: (f := d.find_elements(By.ID, "job-form")) and f[0], 30, "the job form")
    before = service.jobs.list_jobs()[1]
    field = form.find_element(By.NAME, "samples")
    field.clear()
    field.send_keys("60000000")
    form.find_element(By.CSS_SELECTOR, "button[type=submit]").click()
    error = browser.find_element(By.ID, "error")
    wait_until(browser, lambda d: error.is_displayed() and error.text, 30, "the refusal on the page")
    assert error.text == "422 Invalid input samples: Input should be less than or equal to 50000000"
    assert browser.current_url.endswith("#/jobs") and service.jobs.list_jobs()[1] == before
    browser.save_screenshot(str(ARTIFACTS / "dashboard-refused-form.png"))


def test_cancel_from_the_page(server, browser):
    base, service, admin = server
    h = {"Authorization": f"Bearer {admin}"}
    job = httpx.post(
        f"{base}/api/v1/jobs",
        json={"system": "cartpole", "samples": 400, "shard_size": 2, "seed": 11, "check_fraction": 0.0},
        headers=h,
    ).json()
    browser.get(f"{base}/#/jobs/{job['id']}")
    button = wait_until(
        browser,
        lambda d: (b := d.find_elements(By.ID, "cancel-job")) and b[0].is_enabled() and b[0],
        30,
        "an enabled cancel button",
    )
    button.click()
    wait_until(browser, lambda d: header_state(d) == "cancelled", 120, "the page to show cancelled")
    assert httpx.get(f"{base}/api/v1/jobs/{job['id']}", headers=h).json()["state"] == "cancelled"
    assert service.jobs.get_job(job["id"]).cancel_requested


def test_model_and_study_pages(server, browser):
    base, _, admin = server
    h = {"Authorization": f"Bearer {admin}"}
    jobs = httpx.get(f"{base}/api/v1/jobs", params={"state": "succeeded"}, headers=h).json()["items"]
    tiny = {"action_hidden": [8], "sensitivity_hidden": [8], "epochs": 5, "batch_size": 4, "validation_instances": 1}
    training = httpx.post(
        f"{base}/api/v1/trainings", json={"dataset_id": jobs[0]["id"], **tiny, "validation_states": 1}, headers=h
    ).json()
    deadline = time.monotonic() + 240
    while (row := httpx.get(f"{base}/api/v1/trainings/{training['id']}", headers=h).json())["state"] not in (
        "succeeded",
        "failed",
    ):
        assert time.monotonic() < deadline, row
        time.sleep(0.5)
    assert row["state"] == "succeeded", row["error"]
    browser.get(f"{base}/#/models/{row['model_id']}")
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#training-curves path"), 30, "training curves")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#training-curves .chart")) == 2
    assert browser.find_elements(By.CSS_SELECTOR, "#validation-table tbody tr")
    browser.save_screenshot(str(ARTIFACTS / "dashboard-model.png"))
    browser.get(f"{base}/#/models")  # the lists of trainings and of models, read from their pages
    wait_until(browser, lambda d: row["model_id"] in d.find_element(By.ID, "view").text, 30, "the models list")
    assert training["id"] in browser.find_element(By.ID, "view").text

    study = httpx.post(
        f"{base}/api/v1/studies", json={"system": "cartpole", "seed": 2, "strategy": "sobol"}, headers=h
    ).json()
    for k in range(6):
        trial = httpx.post(f"{base}/api/v1/studies/{study['id']}/ask", json={"client_id": "bench"}, headers=h).json()
        tell = {"failed": True, "reason": "crash"} if k == 2 else {"reward": 0.1 * k}
        res = httpx.post(f"{base}/api/v1/studies/{study['id']}/trials/{trial['trial_id']}/tell", json=tell, headers=h)
        assert res.status_code == 200, res.text
    browser.get(f"{base}/#/studies/{study['id']}")
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#study-charts circle"), 30, "the reward plot")
    # five completed episodes in blue, one crash in red, and the best-so-far line
    assert len(browser.find_elements(By.CSS_SELECTOR, "#study-charts circle[fill='#2563eb']")) == 5
    assert len(browser.find_elements(By.CSS_SELECTOR, "#study-charts circle[fill='#dc2626']")) == 1
    assert browser.find_elements(By.CSS_SELECTOR, "#study-charts path")
    best = browser.find_elements(By.CSS_SELECTOR, "#best-theta tbody tr")
    assert [r.find_element(By.TAG_NAME, "td").text for r in best] == ["m_add", "M", "C1", "C2", "C3"]
    browser.save_screenshot(str(ARTIFACTS / "dashboard-study.png"))
    # a study with a head start from that one and a crash budget names its source and the budget
    body = {"system": "cartpole", "seed": 2, "warm_start": [study["id"]], "max_crashes": 2}
    warm = httpx.post(f"{base}/api/v1/studies", json=body, headers=h).json()
    browser.get(f"{base}/#/studies/{warm['id']}")
    wait_until(browser, lambda d: d.find_elements(By.ID, "warm-start"), 30, "the head start")
    source = browser.find_element(By.CSS_SELECTOR, "#warm-start a")
    assert source.text == study["id"] and "6 told trials" in browser.find_element(By.ID, "warm-start").text
    assert "0 of 2" in browser.find_element(By.ID, "view").text  # the crash budget's card
    browser.get(f"{base}/#/studies")
    wait_until(browser, lambda d: study["id"] in d.find_element(By.ID, "view").text, 30, "the studies list")
    browser.save_screenshot(str(ARTIFACTS / "dashboard-studies.png"))


def test_campaign_pages_start_show_and_cancel_one(server, browser):
    base, service, admin = server
    browser.get(f"{base}/#/campaigns")
    # signed in whatever ran before in this browser (the page keeps the token for the tab)
    browser.execute_script("sessionStorage.setItem('paampc-token', arguments[0])", admin)
    browser.refresh()
    form = wait_until(browser, lambda d: d.find_element(By.ID, "campaign-form"), 30, "the campaign form")
    Select(form.find_element(By.NAME, "system")).select_by_value("pointmass")
    rounds = form.find_element(By.NAME, "max_rounds")
    rounds.clear()
    rounds.send_keys("2")
    form.find_element(By.CSS_SELECTOR, "button[type=submit]").click()
    wait_until(browser, lambda d: "/campaigns/" in d.current_url and header_state(d) in ("queued", "running"), 30, "it")
    campaign_id = browser.current_url.rsplit("/", 1)[1]
    assert service.campaigns.get(campaign_id).spec["budget"]["max_rounds"] == 2  # what the form sent
    wait_until(
        browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#rounds-table tbody tr[data-round='0']"), 60, "round 0"
    )
    browser.save_screenshot(str(ARTIFACTS / "dashboard-campaign.png"))
    browser.find_element(By.ID, "cancel-campaign").click()
    wait_until(browser, lambda d: header_state(d) == "cancelled", 60, "the cancellation")
    assert browser.find_element(By.ID, "study-on-best").get_attribute("disabled") is not None  # no model yet
    browser.get(f"{base}/#/campaigns")
    wait_until(
        browser,
        lambda d: d.find_elements(By.CSS_SELECTOR, f"#campaigns-table tr[data-campaign='{campaign_id}']"),
        30,
        "the list",
    )
    # a tested round (as the runner records one) is charted against core-hours, the rewards beside
    # the expert's, and its row shows the nominal plant's reward with the expert's
    rounds = service.campaigns.get(campaign_id).rounds
    figures = {"crash_free": 0.93, "success_true": 0.71, "gain": 0.071, "gain_low": 0.031, "gain_high": 0.116}
    figures |= {"mean_reward_nominal": -0.31, "mean_reward_true": -0.239, "instances": 100}
    figures |= {"nominal_plant_reward": -0.186, "expert_nominal_reward": -0.139, "mpc_nominal_reward": -0.0765}
    selection = {"m0": figures | {"score": 3.66}, "m1": figures | {"crash_free": 1.0, "score": 2.68}}
    tested = {**rounds[0], "test": figures, "core_hours": 2.59, "selection": selection, "model_id": "m0"}
    tested |= {"training_ids": ["t0", "t1"], "init_model_id": "m9"}  # trained from a model, as a later round is
    service.campaigns.save(campaign_id, rounds=[tested, *rounds[1:]])
    browser.get(f"{base}/#/campaigns/{campaign_id}")
    row = wait_until(
        browser, lambda d: d.find_element(By.CSS_SELECTOR, "#rounds-table tbody tr[data-round='0']"), 30, "round 0"
    )
    assert "-0.186 (-0.139)" in row.text.replace("−", "-") and "93 %" in row.text
    assert "t0, t1 from m9" in row.text
    assert row.find_element(By.LINK_TEXT, "m9").get_attribute("href").endswith("#/models/m9")
    chosen = browser.find_element(By.CSS_SELECTOR, "#selection-table tbody tr[data-model='m0']")
    other = browser.find_element(By.CSS_SELECTOR, "#selection-table tbody tr[data-model='m1']")
    assert "(chosen)" in chosen.text and "3.66" in chosen.text
    assert "(chosen)" not in other.text and "100 %" in other.text
    charts = browser.find_elements(By.CSS_SELECTOR, "#campaign-charts svg")
    assert len(charts) == 2 and all(c.find_elements(By.CSS_SELECTOR, "circle") for c in charts)
