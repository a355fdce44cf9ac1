// Open a local page in the system's headless chromium (puppeteer-core, never a downloaded browser)
// and evaluate an expression in it.
// usage: node browser.cjs PAGE.html EXPRESSION [--screenshot OUT.png] [--viewport WxH] [--chromium PATH]
// The page sets window.fapcloneReady (a promise); EXPRESSION is awaited after it and its JSON
// value printed on stdout. Console errors and page errors fail the run (exit 1, the message on stderr).
const fs = require('fs');
const os = require('os');
const path = require('path');
const puppeteer = require(path.join(__dirname, '..', '..', '..', 'node_modules', 'puppeteer-core'));

const FLAGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--autoplay-policy=no-user-gesture-required',
  '--allow-file-access-from-files'];

(async () => {
  const argv = process.argv.slice(2);
  const opt = { screenshot: null, viewport: '1280x900', chromium: process.env.FAPCLONE_CHROMIUM || '/usr/bin/chromium' };
  const pos = [];
  for (let i = 0; i < argv.length; i++) {
    if (argv[i] === '--screenshot') opt.screenshot = argv[++i];
    else if (argv[i] === '--viewport') opt.viewport = argv[++i];
    else if (argv[i] === '--chromium') opt.chromium = argv[++i];
    else pos.push(argv[i]);
  }
  const [page_path, expression] = pos;
  const [vw, vh] = opt.viewport.split('x').map(Number);
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'fapclone-chromium-'));
  const browser = await puppeteer.launch({ executablePath: opt.chromium, headless: true, userDataDir,
    args: [...FLAGS, `--user-data-dir=${userDataDir}`], defaultViewport: { width: vw, height: vh } });
  const errors = [];
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => errors.push(`page error: ${e.message}`));
    page.on('console', (m) => { if (m.type() === 'error') errors.push(`console error: ${m.text()}`); });
    page.on('requestfailed', (r) => errors.push(`request failed: ${r.url().slice(0, 80)}`));
    // self-contained pages: nothing but the page itself, data: and blob: URLs
    page.on('request', (r) => { const u = r.url(); if (!/^(data|blob|about):/.test(u) && u !== 'file://' + path.resolve(page_path))
      errors.push(`network request: ${u.slice(0, 80)}`); });
    await page.goto('file://' + path.resolve(page_path), { waitUntil: 'load', timeout: 120000 });
    await page.waitForFunction('window.fapcloneReady !== undefined', { timeout: 120000 });
    await page.evaluate('window.fapcloneReady');
    const value = await page.evaluate(`(async () => (${expression || 'null'}))()`);
    if (opt.screenshot) await page.screenshot({ path: opt.screenshot });
    if (errors.length) throw new Error(errors.join('; '));
    process.stdout.write(JSON.stringify(value) + '\n');
  } finally {
    await browser.close();
    fs.rmSync(userDataDir, { recursive: true, force: true });
  }
})().catch((e) => { console.error(String(e && e.message || e)); process.exit(1); });
