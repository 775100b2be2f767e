// The report's 3-D view: the mesh, the sparse points and the cameras, turnable (drag), zoomable (wheel)
// and movable (right drag). Bundled with three.js at install time (scripts/build-viewer.sh) and inlined
// into report.html, so that the page needs no network when it is opened.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

function decode(b64, Type) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}

// the textured copy when the page carries one (uvs + an atlas as a data URI), else the vertex colours;
// ``onReady`` runs once the atlas is decoded (at once without one)
function meshObject(m, onReady) {
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(decode(m.positions, Float32Array), 3));
  geo.setIndex(new THREE.BufferAttribute(decode(m.indices, Uint32Array), 1));
  geo.computeVertexNormals();
  let mat;
  if (m.uvs && m.texture) {
    geo.setAttribute("uv", new THREE.BufferAttribute(decode(m.uvs, Float32Array), 2));
    const map = new THREE.TextureLoader().load(m.texture, () => onReady(true));
    map.colorSpace = THREE.SRGBColorSpace;
    map.flipY = true;  // OBJ's convention: v = 0 at the bottom of the atlas
    mat = new THREE.MeshStandardMaterial({ map: map, side: THREE.DoubleSide, roughness: 0.9 });
  } else {
    geo.setAttribute("color", new THREE.BufferAttribute(decode(m.colors, Uint8Array), 3, true));
    mat = new THREE.MeshStandardMaterial({ vertexColors: true, side: THREE.DoubleSide, roughness: 0.8 });
    setTimeout(() => onReady(false), 0);
  }
  return new THREE.Mesh(geo, mat);
}

function pointsObject(p, size) {
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(decode(p, Float32Array), 3));
  return new THREE.Points(geo, new THREE.PointsMaterial({ color: 0x2266cc, size: size, sizeAttenuation: true }));
}

// each camera as a pyramid: its centre joined to the four corners of its image plane at ``depth``
function camerasObject(cams, depth) {
  const seg = [];
  for (const c of cams) {
    const M = new THREE.Matrix4().fromArray(c.c2w).transpose();  // row-major from Python
    const [w, h, fx, fy, cx, cy] = [c.width, c.height, c.fx, c.fy, c.cx, c.cy];
    // OpenCV camera axes: x right, y down, z forward
    const corners = [[0, 0], [w, 0], [w, h], [0, h]].map(([u, v]) =>
      new THREE.Vector3((u - cx) / fx * depth, (v - cy) / fy * depth, depth).applyMatrix4(M));
    const o = new THREE.Vector3(0, 0, 0).applyMatrix4(M);
    for (let i = 0; i < 4; i++) seg.push(o, corners[i], corners[i], corners[(i + 1) % 4]);
  }
  const geo = new THREE.BufferGeometry().setFromPoints(seg);
  return new THREE.LineSegments(geo, new THREE.LineBasicMaterial({ color: 0xcc3322 }));
}

function start(el) {
  const data = JSON.parse(document.getElementById(el.dataset.source).textContent);
  const width = el.clientWidth || 800, height = el.clientHeight || 500;
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  renderer.setClearColor(0xf2f2f2);
  el.appendChild(renderer.domElement);

  const scene = new THREE.Scene();
  let draw = () => {};
  const mesh = meshObject(data.mesh, (textured) => { draw(); measure(textured); });
  scene.add(mesh);
  const box = new THREE.Box3().setFromObject(mesh);
  const size = box.getSize(new THREE.Vector3()).length();
  const centre = box.getCenter(new THREE.Vector3());
  const layers = { points: null, cameras: null };
  if (data.points) layers.points = pointsObject(data.points, size / 300);
  if (data.cameras && data.cameras.length) layers.cameras = camerasObject(data.cameras, size / 8);
  for (const k in layers) if (layers[k]) scene.add(layers[k]);

  const camera = new THREE.PerspectiveCamera(40, width / height, size / 1000, size * 100);
  camera.up.set(0, 0, 1);  // the mesh is levelled: z is up
  camera.position.copy(centre).add(new THREE.Vector3(0.9, -1.2, 0.8).multiplyScalar(size * 0.9));
  scene.add(new THREE.HemisphereLight(0xffffff, 0x666666, 1.6));
  const light = new THREE.DirectionalLight(0xffffff, 1.4);
  camera.add(light);  // a light at the eye: every face the user turns to is lit
  scene.add(camera);

  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(centre);
  draw = () => renderer.render(scene, camera);
  controls.addEventListener("change", draw);
  controls.update();

  for (const k in layers) {
    const box = el.parentElement.querySelector(`input[data-layer=${k}]`);
    if (!box) continue;
    if (!layers[k]) { box.disabled = true; continue; }
    box.addEventListener("change", () => { layers[k].visible = box.checked; draw(); });
  }
  draw();
  // for the page test: how many pixels the frame drew differ from the background, and how many of
  // those are coloured (an untextured white material lit by white light draws only greys)
  function measure(textured) {
    const gl = renderer.getContext();
    const px = new Uint8Array(gl.drawingBufferWidth * gl.drawingBufferHeight * 4);
    gl.readPixels(0, 0, gl.drawingBufferWidth, gl.drawingBufferHeight, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let drawn = 0, coloured = 0;
    for (let i = 0; i < px.length; i += 4) {
      const d = (Math.abs(px[i] - 242) + Math.abs(px[i + 1] - 242) + Math.abs(px[i + 2] - 242)) > 12;
      drawn += d;
      coloured += d && (Math.max(px[i], px[i + 1], px[i + 2]) - Math.min(px[i], px[i + 1], px[i + 2])) > 24;
    }
    el.dataset.textured = textured ? "1" : "0";
    el.dataset.colouredPixels = String(coloured);
    el.dataset.drawnPixels = String(drawn);
  }
}

document.querySelectorAll(".view3d").forEach((el) => {
  try {
    start(el);
  } catch (e) {
    el.textContent = "3-D view unavailable in this browser: " + e.message;
    el.dataset.drawnPixels = "0";
    console.error(e);
  }
});
