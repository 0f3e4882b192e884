// avatarkit's web player: plays a skinned KHR_gaussian_splatting GLB with three.js and Spark.
//
// The page reads the GLB itself (its skin, its animation and the splat attributes), hands
// the splats to Spark as an in-memory 3DGS PLY, and skins them on the GPU with Spark's
// SplatSkinning in linear-blend mode: every bone's rest is the identity and its pose is
// glTF's joint matrix (global joint transform · inverse bind matrix), because Spark
// composes rest⁻¹·pose rather than glTF's pose·bind⁻¹. Linear blending needs the extended
// and covariance splat encodings on both the mesh and the renderer.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { SparkRenderer, SplatMesh, SplatSkinning, SplatSkinningMode } from "@sparkjsdev/spark";

const EXT = "KHR_gaussian_splatting";
const COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4, MAT4: 16 };
const ARRAYS = { 5126: Float32Array, 5121: Uint8Array, 5123: Uint16Array, 5125: Uint32Array };

/** Splits a GLB into its JSON document and binary chunk. */
export function parseGlb(buffer) {
  const view = new DataView(buffer);
  if (view.getUint32(0, true) !== 0x46546c67 || view.getUint32(4, true) !== 2) throw new Error("not a glTF 2.0 GLB");
  let offset = 12, json = null, bin = null;
  while (offset < view.byteLength) {
    const length = view.getUint32(offset, true), type = view.getUint32(offset + 4, true);
    const body = new Uint8Array(buffer, offset + 8, length);
    if (type === 0x4e4f534a) json = JSON.parse(new TextDecoder().decode(body));
    else if (type === 0x004e4942) bin = body;
    offset += 8 + length;
  }
  if (!json || !bin) throw new Error("GLB without a JSON or BIN chunk");
  return { json, bin };
}

/** An accessor's values as a tightly packed typed array (this exporter writes no strides). */
export function accessor(gltf, index) {
  const acc = gltf.json.accessors[index], view = gltf.json.bufferViews[acc.bufferView];
  const Type = ARRAYS[acc.componentType];
  if (!Type || view.byteStride) throw new Error(`accessor ${index}: unsupported layout`);
  const n = acc.count * COMPONENTS[acc.type];
  const start = gltf.bin.byteOffset + (view.byteOffset || 0) + (acc.byteOffset || 0);
  return new Type(gltf.bin.buffer.slice(start, start + n * Type.BYTES_PER_ELEMENT));
}

/** The splat primitive's attributes as an INRIA 3DGS PLY (logit opacity, log scale, wxyz). */
export function splatPly(gltf, primitive) {
  const a = primitive.attributes, get = (name) => accessor(gltf, a[name]);
  const pos = get("POSITION"), rot = get(`${EXT}:ROTATION`), scale = get(`${EXT}:SCALE`), opacity = get(`${EXT}:OPACITY`);
  const n = pos.length / 3;
  let degree = 0;
  while (degree < 3 && a[`${EXT}:SH_DEGREE_${degree + 1}_COEF_0`] !== undefined) degree++;
  const sh = [];
  for (let l = 0; l <= degree; l++) for (let m = 0; m < 2 * l + 1; m++) sh.push(get(`${EXT}:SH_DEGREE_${l}_COEF_${m}`));
  const rest = sh.length - 1;
  const names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"];
  for (let i = 0; i < 3 * rest; i++) names.push(`f_rest_${i}`);
  names.push("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3");
  const header = `ply\nformat binary_little_endian 1.0\nelement vertex ${n}\n` +
    names.map((p) => `property float ${p}\n`).join("") + "end_header\n";
  const head = new TextEncoder().encode(header), P = names.length;
  const values = new Float32Array(n * P);
  for (let i = 0; i < n; i++) {
    const row = values.subarray(i * P, (i + 1) * P);
    row[0] = pos[3 * i]; row[1] = pos[3 * i + 1]; row[2] = pos[3 * i + 2];
    for (let c = 0; c < 3; c++) {
      row[3 + c] = sh[0][3 * i + c];
      for (let k = 0; k < rest; k++) row[6 + c * rest + k] = sh[k + 1][3 * i + c]; // channel-major
    }
    const o = Math.min(Math.max(opacity[i], 1e-7), 1 - 1e-7);
    let j = 6 + 3 * rest;
    row[j++] = Math.log(o / (1 - o));
    for (let c = 0; c < 3; c++) row[j++] = Math.log(Math.max(scale[3 * i + c], 1e-30));
    row[j++] = rot[4 * i + 3]; row[j++] = rot[4 * i]; row[j++] = rot[4 * i + 1]; row[j++] = rot[4 * i + 2];
  }
  const out = new Uint8Array(head.length + values.byteLength); // the header need not end 4-byte aligned
  out.set(head);
  out.set(new Uint8Array(values.buffer), head.length);
  return { bytes: out, count: n, degree };
}

/** The skeleton of a skin: rest TRS of every node, animated by the file's first animation. */
export class Skeleton {
  constructor(gltf, skinIndex) {
    const nodes = gltf.json.nodes;
    this.skin = gltf.json.skins[skinIndex];
    this.parent = new Array(nodes.length).fill(-1);
    nodes.forEach((node, i) => (node.children || []).forEach((c) => (this.parent[c] = i)));
    this.rest = nodes.map((node) => ({
      t: new THREE.Vector3(...(node.translation || [0, 0, 0])),
      r: new THREE.Quaternion(...(node.rotation || [0, 0, 0, 1])),
      s: new THREE.Vector3(...(node.scale || [1, 1, 1])),
    }));
    const ibm = accessor(gltf, this.skin.inverseBindMatrices);
    this.inverseBind = this.skin.joints.map((_, j) => new THREE.Matrix4().fromArray(ibm, 16 * j));
    this.tracks = [];
    this.times = new Float32Array([0]);
    const anim = (gltf.json.animations || [])[0];
    for (const channel of anim ? anim.channels : []) {
      const sampler = anim.samplers[channel.sampler];
      this.times = accessor(gltf, sampler.input);
      this.tracks.push({ node: channel.target.node, path: channel.target.path, values: accessor(gltf, sampler.output) });
    }
  }

  get frameCount() { return this.times.length; }

  /** glTF's joint matrices (global joint transform · inverse bind matrix) at key ``frame``. */
  jointMatrices(frame) {
    const pose = this.rest.map((p) => ({ t: p.t.clone(), r: p.r.clone(), s: p.s.clone() }));
    for (const track of this.tracks) {
      const v = track.values;
      if (track.path === "rotation") pose[track.node].r.fromArray(v, 4 * frame);
      else if (track.path === "translation") pose[track.node].t.fromArray(v, 3 * frame);
      else if (track.path === "scale") pose[track.node].s.fromArray(v, 3 * frame);
    }
    const world = new Array(pose.length);
    const globalOf = (i) => {
      if (!world[i]) {
        const local = new THREE.Matrix4().compose(pose[i].t, pose[i].r, pose[i].s);
        world[i] = this.parent[i] < 0 ? local : globalOf(this.parent[i]).clone().multiply(local);
      }
      return world[i];
    };
    return this.skin.joints.map((node, j) => globalOf(node).clone().multiply(this.inverseBind[j]));
  }
}

/** Camera matrices of an OpenCV pinhole (K, world→camera) for three.js. */
export function setPinhole(camera, K, w2c, width, height, near = 0.01, far = 100) {
  const [fx, cx, fy, cy] = [K[0][0], K[0][2], K[1][1], K[1][2]];
  camera.projectionMatrix.set(
    2 * fx / width, 0, 1 - 2 * cx / width, 0,
    0, 2 * fy / height, 2 * cy / height - 1, 0,
    0, 0, -(far + near) / (far - near), -2 * far * near / (far - near),
    0, 0, -1, 0);
  camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
  const m = new THREE.Matrix4().set(...w2c.flat()).invert(); // camera → world, OpenCV axes
  m.multiply(new THREE.Matrix4().makeScale(1, -1, -1)); // OpenCV (y down, z forward) → OpenGL
  m.decompose(camera.position, camera.quaternion, camera.scale);
  camera.updateMatrixWorld(true);
}

/** Builds the player in ``root`` from the page's settings; resolves to its controls. */
export async function startPlayer(root, settings) {
  const gltf = parseGlb(await (await fetch(settings.glb)).arrayBuffer());
  const meshNode = gltf.json.nodes.findIndex((n) => n.skin !== undefined && n.mesh !== undefined);
  const primitive = gltf.json.meshes[gltf.json.nodes[meshNode].mesh].primitives.find((p) => p.extensions && p.extensions[EXT]);
  const ply = splatPly(gltf, primitive);
  const skeleton = new Skeleton(gltf, gltf.json.nodes[meshNode].skin);

  const [width, height] = settings.size;
  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(width, height);
  renderer.setClearColor(new THREE.Color().setRGB(...settings.background, THREE.SRGBColorSpace), 1);
  root.querySelector("#view").appendChild(renderer.domElement);
  const raster = settings.raster; // the avatar's own rasterizer settings
  const spark = new SparkRenderer({
    renderer, covSplats: true, accumExtSplats: true, sortRadial: false, maxStdDev: 3.0, minAlpha: 1 / 255,
    preBlurAmount: raster.antialiased ? 0 : raster.eps2d, blurAmount: raster.antialiased ? raster.eps2d : 0,
  });
  const scene = new THREE.Scene();
  scene.add(spark);
  const camera = new THREE.PerspectiveCamera(50, width / height, 0.01, 100);
  const mesh = new SplatMesh({ fileBytes: ply.bytes, fileType: "ply", extSplats: true, covSplats: true });
  await mesh.initialized;
  scene.add(mesh);

  const joints = skeleton.skin.joints.length;
  const joint = accessor(gltf, primitive.attributes.JOINTS_0), weight = accessor(gltf, primitive.attributes.WEIGHTS_0);
  const skinning = new SplatSkinning({ mesh, numSplats: ply.count, numBones: joints, mode: SplatSkinningMode.LINEAR_BLEND });
  const identity = new THREE.Matrix4();
  for (let j = 0; j < joints; j++) skinning.setRestMatrix(j, identity);
  const b = new THREE.Vector4(), w = new THREE.Vector4();
  for (let i = 0; i < ply.count; i++) {
    b.fromArray(joint, 4 * i);
    w.fromArray(weight, 4 * i).divideScalar(255); // Spark stores round(w·255): the file's bytes exactly
    skinning.setSplatBones(i, b, w);
  }
  mesh.skinning = skinning;
  mesh.updateGenerator();

  const controls = new OrbitControls(camera, renderer.domElement);
  const centre = new THREE.Vector3(...settings.target);
  // The orbit centre on the camera's axis, at the avatar's depth: the camera keeps its exact
  // pinhole (roll included) until the user drags, which calls the controls' update.
  const aim = (K, w2c) => {
    setPinhole(camera, K, w2c, width, height);
    const forward = new THREE.Vector3(0, 0, -1).applyQuaternion(camera.quaternion);
    const depth = Math.max(centre.clone().sub(camera.position).dot(forward), 0.1);
    controls.target.copy(camera.position).addScaledVector(forward, depth);
  };
  aim(settings.camera.K, settings.camera.w2c);

  const slider = root.querySelector("#frame"), label = root.querySelector("#label"), play = root.querySelector("#play");
  slider.max = String(skeleton.frameCount - 1);
  let frame = 0, playing = false, last = performance.now();
  const setFrame = (i) => {
    frame = Math.max(0, Math.min(skeleton.frameCount - 1, i | 0));
    skeleton.jointMatrices(frame).forEach((m, j) => skinning.setBoneMatrix(j, m));
    skinning.updateBones();
    slider.value = String(frame);
    label.textContent = `${frame + 1} / ${skeleton.frameCount}`;
  };
  slider.addEventListener("input", () => setFrame(Number(slider.value)));
  play.addEventListener("click", () => { playing = !playing; play.textContent = playing ? "pause" : "play"; last = performance.now(); });
  setFrame(0);
  renderer.setAnimationLoop((now) => {
    if (playing && now - last >= 1000 / settings.fps) {
      last = now;
      setFrame((frame + 1) % skeleton.frameCount);
    }
    renderer.render(scene, camera);
  });
  return {
    frameCount: skeleton.frameCount,
    splats: ply.count,
    setFrame,
    get frame() { return frame; },
    get playing() { return playing; },
    /** Puts the camera at an OpenCV pinhole (K [3][3], world→camera [4][4] in glTF's world). */
    setCamera(K, w2c) { aim(K, w2c); },
    /** Resolves once Spark has sorted and drawn the current state: at least ``ms`` and then
     * ``frames`` drawn frames in a row with no sort running or pending (30 s at most). */
    async settle(ms = 300, frames = 3) {
      const start = performance.now();
      let quiet = 0;
      while (performance.now() - start < 30000) {
        await new Promise((r) => requestAnimationFrame(r));
        quiet = spark.sorting || spark.sortDirty ? 0 : quiet + 1;
        if (quiet >= frames && performance.now() - start >= ms) return;
      }
    },
  };
}
