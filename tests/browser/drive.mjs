// Drives relight's pages in headless Chromium (Debian's, through playwright-core: no browser
// download) and prints what it saw as one JSON object on stdout; tests/browser.rs starts the
// servers, runs a scenario and judges the result (pixels against the PNG frames, counts).
//
//   node drive.mjs SCENARIO '{"url": ..., "dir": ..., ...}'
//
// Scenarios: viewer (pictures, slider, URL, pointer readout, playback), stream (frames becoming
// final while the page is open), live (log in, workers, counts moving), measure (time to first
// picture and playback frames per second, for docs/viewer.md).

import { chromium } from 'playwright-core';
import { appendFileSync, readFileSync } from 'node:fs';
import { join } from 'node:path';

const CHROMIUM = process.env.RELIGHT_CHROMIUM || '/usr/bin/chromium';
const FLAGS = ['--headless=new', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--no-sandbox',
  '--disable-background-networking', '--disable-component-update', '--disable-sync', '--no-first-run'];
const TIMEOUT = 60000;

const [scenario, argText] = process.argv.slice(2);
const args = JSON.parse(argText || '{}');
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

async function open(browser, url, viewport = { width: 1000, height: 760 }) {
  const page = await browser.newPage({ viewport, deviceScaleFactor: 1 });
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));
  page.on('console', (m) => {
    if (m.type() === 'error' && !m.text().startsWith('Failed to load resource')) errors.push(m.text());
  });
  page.on('response', (r) => { if (r.status() >= 400) errors.push(`${r.status()} ${r.url()}`); });
  await page.goto(url);
  return { page, errors };
}

// Waits until the viewer has drawn what it was asked to (frame k, nothing pending).
async function settled(page, k) {
  await page.waitForFunction((k) => {
    const r = window.relight;
    if (r.error) return true;
    return r.ready && (k === undefined || r.shownFrame === k) && !window.relightViewer.renderPending;
  }, k, { timeout: TIMEOUT });
  await page.evaluate(() => new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(resolve))));
  const error = await page.evaluate(() => window.relight.error);
  if (error) throw new Error(`the viewer failed: ${error}`);
}

async function canvasShot(page, name) {
  const path = join(args.dir, name);
  await page.locator('#canvas').screenshot({ path });
  return path;
}

// Frames shown per second while playing as fast as the frames arrive and draw.
async function playbackFps(page, seconds) {
  await page.selectOption('#fps', '0');
  const before = await page.evaluate(() => [window.relight.framesShown, performance.now()]);
  await page.click('#play');
  await sleep(seconds * 1000);
  await page.click('#play');
  const after = await page.evaluate(() => [window.relight.framesShown, performance.now()]);
  return { frames: after[0] - before[0], seconds: (after[1] - before[1]) / 1000,
    fps: (after[0] - before[0]) / ((after[1] - before[1]) / 1000) };
}

// Milliseconds to shade and draw the frame shown, waited for to the last pixel (readPixels),
// the median of `count`.
async function drawMs(page, count) {
  return page.evaluate((count) => {
    const viewer = window.relightViewer;
    const gl = viewer.renderer.getContext();
    const pixel = new Uint8Array(4);
    const times = [];
    for (let i = 0; i < count; i++) {
      const start = performance.now();
      viewer.upload();
      viewer.render();
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
      times.push(performance.now() - start);
    }
    return times.sort((a, b) => a - b)[Math.floor(count / 2)];
  }, count);
}

const scenarios = {
  async viewer(browser) {
    const { url, last } = args;
    const { page, errors } = await open(browser, `${url}?frame=1&size=job`);
    await settled(page, 1);
    const result = { firstPictureMs: await page.evaluate(() => window.relight.firstPictureMs) };
    result.first = await canvasShot(page, 'view-first.png');
    // The slider, as a user moves it: focus it and press End.
    await page.focus('#frame');
    await page.keyboard.press('End');
    await settled(page, last);
    result.last = await canvasShot(page, 'view-last.png');
    result.search = await page.evaluate(() => location.search);
    result.label = await page.textContent('#frame-label');
    // The pointer's readout at the middle of the picture.
    const box = await page.locator('#canvas').boundingBox();
    await page.mouse.move(box.x + box.width / 2, box.y + box.height * 0.8);
    await page.waitForFunction(() => window.relight.picked !== null, null, { timeout: TIMEOUT });
    result.picked = await page.evaluate(() => [window.relight.picked, window.relight.pickedValue]);
    result.readout = await page.textContent('#readout');
    result.playback = await playbackFps(page, 2);
    // A link with ?frame=K opens frame K.
    const linked = await open(browser, `${url}${result.search}&size=job`);
    await settled(linked.page, last);
    result.linked = await canvasShot(linked.page, 'view-linked.png');
    const whole = await open(browser, `${url}?frame=${last}`, { width: 1100, height: 760 });
    await settled(whole.page, last);
    result.page = join(args.dir, 'viewer.png');
    await whole.page.screenshot({ path: result.page });
    result.errors = [...errors, ...linked.errors, ...whole.errors];
    return result;
  },

  async stream(browser) {
    const { url, npy, full, frameBytes, frames } = args;
    const { page, errors } = await open(browser, `${url}?frame=1`);
    await settled(page, 1);
    const before = await page.evaluate(() => ({
      finalFrames: window.relight.finalFrames, sliderMax: Number(document.getElementById('frame').max),
      label: document.getElementById('frame-label').textContent,
    }));
    // The rest of the file, a frame at a time, as a job writing frames in order would.
    const bytes = readFileSync(full);
    let at = readFileSync(npy).length;
    while (at < bytes.length) {
      appendFileSync(npy, bytes.subarray(at, at + frameBytes));
      at += frameBytes;
      await sleep(100);
    }
    await page.waitForFunction((n) => window.relight.finalFrames === n, frames, { timeout: TIMEOUT });
    await page.focus('#frame');
    await page.keyboard.press('End');
    await settled(page, frames);
    const after = await page.evaluate(() => ({
      finalFrames: window.relight.finalFrames, shown: window.relight.shownFrame,
      sliderMax: Number(document.getElementById('frame').max),
    }));
    return { before, after, errors };
  },

  async live(browser) {
    const { url, token, workers } = args;
    const { page, errors } = await open(browser, `${url}/live`);
    const result = { loginForm: await page.locator('input[name=token]').count() };
    if (result.loginForm) {
      result.beforeLogin = errors.splice(0); // the page itself answers 401 until then
      await page.fill('input[name=token]', token);
      await Promise.all([page.waitForNavigation(), page.click('button[type=submit]')]);
    }
    await page.waitForFunction((n) => {
      const s = window.relightLive && window.relightLive.last;
      return s && s.workers.length >= n && s.batches.done > 0;
    }, workers, { timeout: TIMEOUT });
    result.first = await page.evaluate(() => window.relightLive.last);
    await page.waitForFunction((done) => window.relightLive.last.batches.done > done, result.first.batches.done,
      { timeout: TIMEOUT });
    result.later = await page.evaluate(() => window.relightLive.last);
    result.rows = await page.$$eval('#workers tbody tr', (rows) => rows.map((r) => [...r.cells].map((c) => c.textContent)));
    result.counts = await page.textContent('#counts');
    result.tokenInPage = (await page.content()).includes(token);
    result.url = page.url();
    result.page = join(args.dir, 'live.png');
    await page.screenshot({ path: result.page, fullPage: true });
    result.errors = errors;
    return result;
  },

  async measure(browser) {
    const { url, runs, seconds } = args;
    const firstPicture = [];
    let playback = null;
    for (let i = 0; i < runs; i++) {
      const context = await browser.newContext({ viewport: { width: 1000, height: 760 }, deviceScaleFactor: 1 });
      const page = await context.newPage();
      await page.goto(`${url}?frame=1`);
      await settled(page, 1);
      firstPicture.push(await page.evaluate(() => window.relight.firstPictureMs));
      if (i === runs - 1) {
        playback = await playbackFps(page, seconds);
        playback.drawMs = await drawMs(page, 10);
      }
      await context.close();
    }
    return { firstPictureMs: firstPicture, playback };
  },
};

const browser = await chromium.launch({ executablePath: CHROMIUM, args: FLAGS });
try {
  if (!scenarios[scenario]) throw new Error(`no scenario ${scenario}`);
  console.log(JSON.stringify(await scenarios[scenario](browser)));
} finally {
  await browser.close();
}
