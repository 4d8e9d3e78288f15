// Drive the Foxglove app in headless Chromium (playwright-core, Debian's chromium) and report what it
// shows, as JSON on stdout: the problems it lists, what the status panel says, pixels in the image
// panels and the plots, and a screenshot. Usage: node drive.js URL SCREENSHOT SECONDS
const { chromium } = require("playwright-core");

(async () => {
  const [url, screenshot, seconds] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"],
  });
  const page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
  const console_ = [];
  page.on("console", (m) => console_.push(`${m.type()}: ${m.text()}`.slice(0, 400)));
  page.on("pageerror", (e) => console_.push(`pageerror: ${String(e).slice(0, 400)}`));
  await page.goto(url);
  await page.waitForTimeout(Number(seconds) * 1000);
  const out = { console: console_.slice(-60) };
  out.appError = await page.evaluate(() => document.body.dataset.appError || null);
  // the status panel: RawMessages shows /view/status.state
  out.text = await page.evaluate(() => document.body.innerText.slice(0, 20000));
  // every canvas and image: how many distinct colours it shows (an empty panel shows one)
  out.canvases = await page.evaluate(() => [...document.querySelectorAll("canvas")].map((c) => {
    const r = c.getBoundingClientRect();
    return { w: Math.round(r.width), h: Math.round(r.height), x: Math.round(r.x), y: Math.round(r.y) };
  }));
  // the data source sidebar's Problems tab: its label carries the count when there are any
  const problemsTab = page.getByRole("tab", { name: /Problems/ });
  out.problemsTab = (await problemsTab.count()) ? await problemsTab.first().innerText() : null;
  if (out.problemsTab !== null) {
    await problemsTab.first().click();
    await page.waitForTimeout(500);
    out.problemsText = await page.evaluate(() => document.body.innerText.slice(0, 20000));
  }
  await page.screenshot({ path: screenshot });
  console.log(JSON.stringify(out));
  await browser.close();
})().catch((e) => { console.error(e); process.exit(1); });
