// Checks of an exported head with the project's npm tools (run by hifihead/export/web.py):
//   node webcheck.mjs validate FILE.glb
//       -> the Khronos glTF validator's report (JSON) on stdout
//   node webcheck.mjs shots CHROMIUM URL OUTDIR SHOTS_JSON [WIDTH HEIGHT]
//       -> opens URL (the viewer page) in headless Chromium (software WebGL), waits for the
//          page's `viewer.ready`, then for each {name, weights, points, page} of SHOTS_JSON
//          (page: another page, relative to the server root, opened first) sets the
//          blendshape weights, writes OUTDIR/<name>.png and projects `points` (model
//          coordinates) to page pixels; prints {names, meshes, shots: {name: pixels}, console}
//          as JSON on stdout.
import fs from "node:fs";
import path from "node:path";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
const [mode, ...args] = process.argv.slice(2);

if (mode === "validate") {
  const validator = require("gltf-validator");
  const data = fs.readFileSync(args[0]);
  const report = await validator.validateBytes(new Uint8Array(data), { uri: path.basename(args[0]), maxIssues: 200 });
  process.stdout.write(JSON.stringify(report));
} else if (mode === "shots") {
  const puppeteer = require("puppeteer-core");
  const [chromium, url, outdir, shotsJson, width = "800", height = "600"] = args;
  const shots = JSON.parse(fs.readFileSync(shotsJson, "utf8"));
  const browser = await puppeteer.launch({
    executablePath: chromium, headless: true,
    args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu-sandbox"],
  });
  const messages = [];
  let page = null;
  // one tab per page, each waited for by polling window.viewer
  const open = async (target) => {
    if (page) await page.close();
    page = await browser.newPage();
    page.on("console", (m) => messages.push({ type: m.type(), text: m.text() }));
    page.on("pageerror", (e) => messages.push({ type: "pageerror", text: String(e) }));
    page.on("requestfailed", (r) => messages.push({ type: "requestfailed", text: r.url() }));
    await page.setViewport({ width: Number(width), height: Number(height) });
    const response = await page.goto(target, { waitUntil: "load", timeout: 60000 });
    if (response.status() >= 400) throw new Error(`${target}: HTTP ${response.status()}`);
    for (let t = 0; !(await page.evaluate("window.viewer !== undefined")); t += 50) {
      if (t > 60000) throw new Error(`${target}: the viewer did not start within 60 s`);
      await new Promise((r) => setTimeout(r, 50));
    }
    return page.evaluate("window.viewer.ready");
  };
  try {
    const info = await open(url);
    const result = { ...info, shots: {}, console: messages };
    fs.mkdirSync(outdir, { recursive: true });
    for (const shot of shots) {
      if (shot.page) await open(new URL(shot.page, new URL("/", url)).href);
      const pixels = await page.evaluate((s) => {
        window.viewer.setWeights(s.weights);
        return (s.points || []).map((p) => window.viewer.project(p));
      }, shot);
      await page.screenshot({ path: path.join(outdir, shot.name + ".png") });
      result.shots[shot.name] = pixels;
    }
    process.stdout.write(JSON.stringify(result));
  } catch (e) {
    process.stderr.write("page messages: " + JSON.stringify(messages) + "\n");
    throw e;
  } finally {
    await browser.close();
  }
} else {
  process.stderr.write("usage: node webcheck.mjs validate FILE | shots CHROMIUM URL OUTDIR SHOTS_JSON [W H]\n");
  process.exit(2);
}
