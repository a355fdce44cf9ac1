// fapclone's three.js view of an animated clone glb (render/gltf.py): one module shared by the
// viewer page and the tests. The scene frame is camera 0's in OpenGL axes, so the camera sits at the
// origin with the identity orientation and a projection built from the pinhole K (the same formula as
// render/gl.py's projection_gl: OpenCV pixel (0, 0) is the centre of the top-left pixel).
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

export function projectionFromK(K, width, height, znear, zfar) {
  const [fx, s, cx0] = K[0];
  const fy = K[1][1], cy0 = K[1][2];
  const cx = cx0 + 0.5, cy = cy0 + 0.5;
  const m = new THREE.Matrix4();
  m.set(2 * fx / width, -2 * s / width, 1 - 2 * cx / width, 0,
        0, 2 * fy / height, 2 * cy / height - 1, 0,
        0, 0, (zfar + znear) / (znear - zfar), 2 * zfar * znear / (znear - zfar),
        0, 0, -1, 0);
  return m;
}

export function base64ToBytes(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

export function bytesToBase64(bytes) {
  let s = '';
  for (let i = 0; i < bytes.length; i += 0x8000) s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
  return btoa(s);
}

// CloneView(canvas, glbBytes, {K, size: [W, H], lit}) — await view.ready; view.setTime(t); view.render();
export class CloneView {
  constructor(canvas, glbBytes, options) {
    this.canvas = canvas;
    this.K = options.K;
    [this.width, this.height] = options.size;
    this.renderer = new THREE.WebGLRenderer({ canvas, alpha: true, antialias: false, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.renderer.setSize(this.width, this.height, false);
    this.renderer.setClearColor(0x000000, 0);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera();
    this.camera.projectionMatrix.copy(projectionFromK(this.K, this.width, this.height, 0.01, 100.0));
    this.camera.projectionMatrixInverse.copy(this.camera.projectionMatrix).invert();
    this.scene.add(this.camera);
    this.ready = this._load(glbBytes, options.lit === true);
  }

  async _load(bytes, lit) {
    const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);
    const gltf = await new GLTFLoader().parseAsync(buffer, '');
    this.gltf = gltf;
    this.scene.add(gltf.scene);
    gltf.scene.traverse((o) => { if (o.isMesh && !this.mesh) this.mesh = o; });
    this.mesh.frustumCulled = false;
    this.extras = gltf.parser.json.meshes[0].extras;
    this.textureMaterial = this.mesh.material;
    if (!lit) {   // unlit: the clone's texture as it is (sampled from the video), blended at P
      this.mesh.material = await this._blendedMaterial(gltf);
    } else {
      this.scene.add(new THREE.AmbientLight(0xffffff, 1.2));
      const d = new THREE.DirectionalLight(0xffffff, 1.5);
      d.position.set(-0.35, 0.45, 1.0);
      this.scene.add(d);
    }
    // a dense mesh (thousands of triangles on a few hundred pixels) gets a fainter wireframe
    const triangles = (this.mesh.geometry.index ? this.mesh.geometry.index.count : 0) / 3;
    const opacity = Math.min(0.45, Math.max(0.12, 1500 / Math.max(triangles, 1)));
    this.wireMaterial = new THREE.MeshBasicMaterial({ color: 0x33ff66, wireframe: true, transparent: true, opacity });
    this.solidMaterial = this.mesh.material;
    this.mixer = new THREE.AnimationMixer(gltf.scene);
    this.clip = gltf.animations[0] || null;
    if (this.clip) {
      const action = this.mixer.clipAction(this.clip);
      action.setLoop(THREE.LoopOnce, 1);
      action.clampWhenFinished = true;
      action.play();
    }
    this.setTime(0);
    return this;
  }

  // The clone's blend law (render/clone.py Clone.blend_weights): w_k = softmax(−‖P − P_k‖ / σ) over
  // the key textures (the KHR_materials_variants materials 1…K), mixed in the textures' own 8-bit
  // sRGB values as Clone.blended_texture does, then decoded to linear for three.js.
  async _blendedMaterial(gltf) {
    const fc = this.extras.fapclone;
    const K = fc.texture_names.length;
    const mat = new THREE.MeshBasicMaterial({ map: this.textureMaterial.map });
    if (K < 1 || K > 4) return mat;
    const keys = [];
    for (let k = 0; k < K; k++) {
      const t = (await gltf.parser.getDependency('texture', k + 1)).clone();
      t.colorSpace = THREE.NoColorSpace;
      t.needsUpdate = true;
      keys.push(t);
    }
    this.blend = { keys: fc.key_postures, sigma: fc.blend_sigma, weights: new THREE.Vector4() };
    mat.onBeforeCompile = (shader) => {
      const samplers = keys.map((t, k) => { shader.uniforms[`keyTex${k}`] = { value: t }; return `uniform sampler2D keyTex${k};`; });
      shader.uniforms.keyWeights = { value: this.blend.weights };
      const sum = keys.map((t, k) => `keyWeights[${k}] * texture2D( keyTex${k}, vMapUv )`).join(' + ');
      shader.fragmentShader = `${samplers.join('\n')}\nuniform vec4 keyWeights;\n` + shader.fragmentShader.replace(
        'vec4 sampledDiffuseColor = texture2D( map, vMapUv );',
        `vec4 sampledDiffuseColor = sRGBTransferEOTF( ${sum} );`);
    };
    mat.customProgramCacheKey = () => `fapclone-blend-${K}`;
    return mat;
  }

  blendWeights(P) {
    const z = this.blend.keys.map((Pk) => -Math.sqrt(Pk.reduce((a, v, i) => a + (P[i] - v) ** 2, 0) + 1e-12) / this.blend.sigma);
    const zmax = Math.max(...z);
    const e = z.map((v) => Math.exp(v - zmax));
    const s = e.reduce((a, v) => a + v, 0);
    return e.map((v) => v / s);
  }

  setWireframe(on) { this.mesh.material = on ? this.wireMaterial : this.solidMaterial; }

  setTime(t) {
    if (this.clip) this.mixer.setTime(Math.min(Math.max(t, 0), this.clip.duration));
    this.scene.updateMatrixWorld(true);
    this.time = t;
    if (this.blend) {
      const w = this.blendWeights(this.weights());
      this.blend.weights.set(w[0] || 0, w[1] || 0, w[2] || 0, w[3] || 0);
    }
  }

  weights() { return Array.from(this.mesh.morphTargetInfluences); }

  render() { this.renderer.render(this.scene, this.camera); }

  // (H, W, 3) RGB of the last render, rows from the top: base64 bytes
  pixels() {
    const gl = this.renderer.getContext();
    const W = this.width, H = this.height;
    const px = new Uint8Array(W * H * 4);
    gl.readPixels(0, 0, W, H, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const out = new Uint8Array(W * H * 3);
    for (let y = 0; y < H; y++) for (let x = 0; x < W; x++) for (let c = 0; c < 3; c++) out[((H - 1 - y) * W + x) * 3 + c] = px[(y * W + x) * 4 + c];
    return bytesToBase64(out);
  }

  // (H, W) coverage of the last render, rows from the top, 1 where the clone is drawn: base64 bytes
  silhouette() {
    const gl = this.renderer.getContext();
    const W = this.width, H = this.height;
    const px = new Uint8Array(W * H * 4);
    gl.readPixels(0, 0, W, H, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const out = new Uint8Array(W * H);
    for (let y = 0; y < H; y++) for (let x = 0; x < W; x++) out[(H - 1 - y) * W + x] = px[(y * W + x) * 4 + 3] > 127 ? 1 : 0;
    return bytesToBase64(out);
  }

  // feature points (F, 2) in OpenCV pixels, from the morphed vertices three.js computes
  featurePoints() {
    const fp = this.extras.fapclone.feature_points;
    const v = new THREE.Vector3(), acc = new THREE.Vector3();
    const out = [];
    for (let f = 0; f < fp.labels.length; f++) {
      acc.set(0, 0, 0);
      for (let k = 0; k < 3; k++) {
        this.mesh.getVertexPosition(fp.vertices[f][k], v);
        acc.addScaledVector(v, fp.weights[f][k]);
      }
      acc.applyMatrix4(this.mesh.matrixWorld).project(this.camera);
      out.push([(acc.x + 1) / 2 * this.width - 0.5, (1 - acc.y) / 2 * this.height - 0.5]);
    }
    return out;
  }
}
