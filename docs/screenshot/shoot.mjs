// node shoot.mjs OUT.png [WAIT_SECONDS]: screenshot of the Rerun web viewer served on 127.0.0.1:9090 (gRPC proxy on 9876).
import { chromium } from "playwright-core";

const out = process.argv[2] ?? "screenshot.png";
const waitSeconds = Number(process.argv[3] ?? 45);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"],
});
const page = await browser.newPage({ viewport: { width: 1600, height: 900 } });
page.on("console", (msg) => { if (msg.type() === "error") console.error("viewer:", msg.text()); });
await page.goto("http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy");
await page.waitForTimeout(waitSeconds * 1000);  // the wasm bundle is large and the software rasterizer slow
await page.screenshot({ path: out });
await browser.close();
console.log(`wrote ${out}`);
