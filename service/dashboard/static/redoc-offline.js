// ReDoc (served by fastapi-offline) draws its maker's logo from cdn.redoc.ly in its sidebar, and
// has no option to leave it out: on this offline page the logo's address is this service's icon.
"use strict";

(() => {
  const offline = (value) => (String(value).startsWith("https://cdn.redoc.ly/") ? "/favicon.ico" : value);
  const src = Object.getOwnPropertyDescriptor(HTMLImageElement.prototype, "src");
  Object.defineProperty(HTMLImageElement.prototype, "src", {
    ...src,
    set(value) {
      src.set.call(this, offline(value));
    },
  });
})();
