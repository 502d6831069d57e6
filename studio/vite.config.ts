import { defineConfig } from "vite";

// Served by the lowdim API at "/" (same origin); `npm run dev` proxies the API.
export default defineConfig({
  base: "/",
  build: { outDir: "dist", emptyOutDir: true, chunkSizeWarningLimit: 1500 },
  server: { proxy: { "/v1": "http://127.0.0.1:8000" } },
});
