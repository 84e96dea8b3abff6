// fleetd view: the site's map (issue 21, fleetd/view/mapview.py). Loaded after the page's own
// script: asks api/map and, when the config has a map, puts it as <image id="site-map"> first in
// <svg id="map"> (under the grid, the obstacles and the robots), at the map's bounds in the
// page's frame (world (x, y) [m] -> SVG (x, -y)), and grows the page's view to it.
"use strict";
(async () => {
  let info = null;
  try {
    const res = await fetch("api/map", {cache: "no-store"});
    if (res.ok) info = (await res.json()).map;
  } catch (err) {
    return;  // no map route: an older server
  }
  const svg = document.getElementById("map");
  if (!info || !svg) return;
  const [x0, x1, y0, y1] = info.bounds;
  const img = document.createElementNS("http://www.w3.org/2000/svg", "image");
  img.setAttribute("id", "site-map");
  img.setAttribute("href", info.image);
  img.setAttribute("x", x0);
  img.setAttribute("y", -y1);
  img.setAttribute("width", x1 - x0);
  img.setAttribute("height", y1 - y0);
  img.setAttribute("preserveAspectRatio", "none");
  img.setAttribute("style", "image-rendering: pixelated");
  img.setAttribute("data-file", info.file);
  svg.insertBefore(img, svg.firstChild);
  if (typeof grow === "function" && typeof applyBounds === "function") {
    grow(x0, y0, 0);
    grow(x1, y1, 0);
    applyBounds();
  }
})();
