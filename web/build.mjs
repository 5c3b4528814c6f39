// Bundles the UI into the Python package (python/digital_clay/server/static): one script, one
// stylesheet and the page, all served by the device's own server — nothing from a CDN.
import { build } from "esbuild";
import { copyFileSync, mkdirSync } from "node:fs";

const out = new URL("../python/digital_clay/server/static/", import.meta.url).pathname;
mkdirSync(out, { recursive: true });
await build({
  entryPoints: ["src/main.ts"],
  bundle: true,
  minify: true,
  sourcemap: true,
  target: "es2022",
  format: "esm",
  outdir: out,
  logLevel: "warning",
});
copyFileSync("src/index.html", out + "index.html");
