// The Rerun web viewer, from this service's own copy of it (/ui/viewer/<version>/), opening the
// recording or live stream named by the page. The viewer would also reach rerun's own sites (its
// telemetry, its version check, its list of examples): those requests are answered here with
// "204 No Content", so the page never talks to any origin but this service and the run's stream.
"use strict";

(() => {
  const { recording, assets } = document.body.dataset;
  const allowed = new Set([window.location.origin, new URL(recording.replace(/^rerun\+/, "")).origin]);
  const fetchHere = window.fetch.bind(window);
  window.fetch = (input, init) => {
    const url = new URL(input instanceof Request ? input.url : input, window.location.href);
    if (allowed.has(url.origin)) return fetchHere(input, init);
    return Promise.resolve(new Response(null, { status: 204, statusText: "offline" }));
  };

  const status = document.getElementById("viewer-status");
  const canvas = document.getElementById("viewer");

  async function start() {
    await wasm_bindgen({ module_or_path: `${assets}re_viewer_bg.wasm` });
    const handle = new wasm_bindgen.WebHandle({
      url: [recording],
      hide_welcome_screen: true,
      check_for_updates_on_startup: false,
      enable_history: false,
      persist: false,
    });
    await handle.start(canvas);
    status.textContent = "";
    document.body.dataset.viewer = "started";
    const watch = window.setInterval(() => {
      if (!handle.has_panicked()) return;
      window.clearInterval(watch);
      status.textContent = `the viewer crashed: ${handle.panic_message()}`;
      document.body.dataset.viewer = "crashed";
    }, 1000);
  }

  start().catch((error) => {
    status.textContent = `the viewer could not start: ${error}`;
    document.body.dataset.viewer = "failed";
    console.error(error);
  });
})();
