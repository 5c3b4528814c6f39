// Bundles the UI into the Python package (python/digital_clay/server/static): one script, one
// stylesheet and the page, all served by the device's own server — nothing from a CDN. The HTTP
// API's interactive page (/docs) takes Swagger UI's prebuilt script and stylesheet from
// swagger-ui-dist, into static/api-docs/.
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
const apiDocs = out + "api-docs/";
mkdirSync(apiDocs, { recursive: true });
for (const file of ["swagger-ui-bundle.js", "swagger-ui.css", "swagger-ui-bundle.js.LICENSE.txt", "LICENSE", "NOTICE"]) {
  copyFileSync(`node_modules/swagger-ui-dist/${file}`, apiDocs + file);
}
