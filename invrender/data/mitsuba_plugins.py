"""Mitsuba 3 plugins written in Python/Dr.Jit for the models and lights Mitsuba lacks.

Registered once per variant by :func:`register_plugins` (the dataset writer calls it
on first use). Each plugin evaluates the same formula as its PyTorch counterpart in
:mod:`invrender.shading` — written again here, independently, in Dr.Jit, so that the
tests comparing the two check both.

BSDFs (local shading frame: ``n = +z``, ``x = ∂p/∂u`` the tangent; ``si.wi`` toward the
viewer, ``wo`` toward the light; ``eval`` returns ``f_r · cos θ_o``):

- ``invrender_phong``: ``form`` = ``phong`` | ``blinn_phong``, ``normalized`` (bool);
  textures ``albedo``, ``specular`` (colour), ``shininess``.
- ``invrender_oren_nayar``: ``qualitative`` (bool); ``albedo``, ``sigma`` (evaluated
  in float64: the full model cancels to 1e-3 relative in float32 near its zero).
- ``invrender_cook_torrance``: ``distribution`` = ``beckmann`` | ``ggx`` | ``gaussian``,
  ``geometry`` = ``vcavity`` | ``smith`` | ``smith_correlated``, ``fresnel`` = ``none`` |
  ``schlick`` | ``dielectric`` | ``conductor``; ``k_s`` (float); textures ``albedo``,
  ``roughness`` (``α = max(roughness², 1e-4)``), ``f0``, ``eta``, ``k``.
- ``invrender_ward``: ``albedo``, ``specular``, ``alpha_x``, ``alpha_y``.

Their ``sample`` draws cosine-weighted directions (unbiased for any of these BRDFs,
not importance sampling the lobes); datasets are rendered with emitter sampling only.

Emitters:

- ``invrender_point``: ``position``, ``intensity`` (rgb), ``kc``, ``kl``, ``kq``:
  incident radiance ``I / (kc + kl·d + kq·d²)`` (a delta-position light).
- ``invrender_volume``: ``shape`` = ``box`` | ``sphere``, ``center``, ``half_size``
  (box) or ``radius`` (sphere), ``emission`` (rgb, W·m⁻³·sr⁻¹): an optically thin
  volume emitting uniformly and isotropically. Radiance toward a point is
  ``emission × chord length`` of the ray through the volume; directions are sampled
  uniformly in the cone that bounds the volume (its bounding sphere), so the estimate
  is ``emission · chord / pdf``.
"""

from __future__ import annotations

import math

import numpy as np

COS_EPS = 1e-6
ALPHA_MIN = 1e-4
TINY = 1e-12

_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)
GL_NODES = [float(0.5 * (x + 1.0)) for x in _GL_X]
GL_WEIGHTS = [float(0.5 * w) for w in _GL_W]

BSDF_PLUGINS = ("invrender_phong", "invrender_oren_nayar", "invrender_cook_torrance",
                "invrender_ward")
EMITTER_PLUGINS = ("invrender_point", "invrender_volume")

_registered: set[str] = set()


def register_plugins(mi) -> None:
    """Register every plugin with the current Mitsuba variant (idempotent)."""
    variant = mi.variant()
    if variant in _registered:
        return
    classes = _build(mi)
    for name, cls in classes.items():
        if name in BSDF_PLUGINS:
            mi.register_bsdf(name, lambda props, cls=cls: cls(props))
        else:
            mi.register_emitter(name, lambda props, cls=cls: cls(props))
    _registered.add(variant)


def _build(mi) -> dict[str, type]:  # noqa: C901 (one closure per plugin)
    import drjit as dr

    Float = mi.Float
    F64 = dr.float64_array_t(Float) if dr.is_array_v(Float) else float

    def zeros(cls):
        """A zero-initialised Mitsuba struct (``dr.zeros`` needs a JIT variant)."""
        return dr.zeros(cls) if dr.is_jit_v(Float) else cls()

    def safe_sqrt(x):
        return dr.select(x > TINY, dr.sqrt(dr.maximum(x, TINY)), 0.0)

    def spow(x, n):
        return dr.select(x > 0, dr.exp(n * dr.log(dr.maximum(x, TINY))), 0.0)

    def front_mask(si, wo):
        return (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)

    def half_vector(wi, wo):
        h = wi + wo
        return h * dr.rsqrt(dr.squared_norm(h) + 1e-12)

    def tex(props, name, default):
        return props.get_unbounded_texture(name, default)

    class _Base(mi.BSDF):
        """Shared flags, cosine-weighted sampling and pdf."""

        glossy = True

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            if self.glossy:
                flags = flags | mi.BSDFFlags.GlossyReflection
            self.m_components = [flags]
            self.m_flags = flags

        def f_cos(self, si, wo, active):  # f_r · cos θ_o, to override
            raise NotImplementedError

        def eval(self, ctx, si, wo, active=True):
            active = active & front_mask(si, wo)
            value = self.f_cos(si, wo, active)
            return dr.select(active, value, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            active = active & front_mask(si, wo)
            return dr.select(active, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            wo = mi.warp.square_to_cosine_hemisphere(sample2)
            bs = zeros(mi.BSDFSample3f)
            bs.wo = wo
            bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(wo)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DiffuseReflection)
            bs.sampled_component = mi.UInt32(0)
            active = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (bs.pdf > 0)
            value = self.eval(ctx, si, wo, active) / dr.maximum(bs.pdf, 1e-12)
            return bs, dr.select(active, value, 0.0)

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys=None):
            pass

    class Phong(_Base):
        def __init__(self, props):
            super().__init__(props)
            self.form = str(props.get("form", "phong"))
            if self.form not in ("phong", "blinn_phong"):
                raise ValueError(f"invrender_phong: form must be 'phong' or 'blinn_phong', "
                                 f"not {self.form!r}")
            self.normalized = bool(props.get("normalized", False))
            self.albedo = tex(props, "albedo", 0.5)
            self.specular = tex(props, "specular", 0.0)
            self.shininess = tex(props, "shininess", 1.0)

        def f_cos(self, si, wo, active):
            wi = si.wi
            cl, cv = wo.z, wi.z
            kd = self.albedo.eval(si, active)
            ks = self.specular.eval(si, active)
            n = self.shininess.eval_1(si, active)
            if self.form == "blinn_phong":
                c = half_vector(wi, wo).z
            else:
                c = 2.0 * cl * cv - dr.dot(wo, wi)
            lobe = spow(c, n)
            if self.normalized:
                k = (n + 8.0) / (8.0 * dr.pi) if self.form == "blinn_phong" \
                    else (n + 2.0) / (2.0 * dr.pi)
                return (kd / dr.pi + ks * (k * lobe)) * cl
            return (kd * cl + ks * (lobe * cl / dr.maximum(cl, COS_EPS))) / dr.pi

        def to_string(self):
            return f"InvrenderPhong[form={self.form}, normalized={self.normalized}]"

    class OrenNayar(_Base):
        glossy = False

        def __init__(self, props):
            super().__init__(props)
            self.qualitative = bool(props.get("qualitative", False))
            self.albedo = tex(props, "albedo", 0.5)
            self.sigma = tex(props, "sigma", 0.0)

        def f_cos(self, si, wo, active):
            # Evaluated in float64: near the zero crossing of the full model (σ ≳ 0.7,
            # grazing, opposite azimuths) float32 cancellation reaches 1e-3 relative.
            wi = si.wi
            rho = self.albedo.eval(si, active)
            s2 = F64(dr.square(self.sigma.eval_1(si, active)))
            lx, ly, lz = F64(wo.x), F64(wo.y), F64(wo.z)
            vx, vy, vz = F64(wi.x), F64(wi.y), F64(wi.z)
            li2 = lx * lx + ly * ly
            vi2 = vx * vx + vy * vy
            theta_i = dr.atan2(safe_sqrt(li2), lz)
            theta_r = dr.atan2(safe_sqrt(vi2), vz)
            a = dr.maximum(theta_i, theta_r)
            b = dr.minimum(theta_i, theta_r)
            cos_phi = (lx * vx + ly * vy) * dr.rsqrt(li2 + 1e-12) * dr.rsqrt(vi2 + 1e-12)
            cos_phi = dr.clip(cos_phi, -1.0, 1.0)

            def tan(x):
                return dr.sin(x) / dr.maximum(dr.cos(x), COS_EPS)

            out = []
            if self.qualitative:
                big_a = 1.0 - 0.5 * s2 / (s2 + 0.33)
                big_b = 0.45 * s2 / (s2 + 0.09)
                l1 = big_a + big_b * dr.maximum(cos_phi, 0.0) * dr.sin(a) * tan(b)
                for ch in range(3):
                    out.append(Float(F64(rho[ch]) * l1 / dr.pi * lz))
            else:
                c1 = 1.0 - 0.5 * s2 / (s2 + 0.33)
                k2 = 0.45 * s2 / (s2 + 0.09)
                tb = 2.0 * b / dr.pi
                c2 = dr.select(cos_phi >= 0, k2 * dr.sin(a), k2 * (dr.sin(a) - tb * tb * tb))
                c3 = 0.125 * s2 / (s2 + 0.09) * dr.square(4.0 * a * b / (dr.pi * dr.pi))
                l1 = c1 + cos_phi * c2 * tan(b) + (1.0 - dr.abs(cos_phi)) * c3 * tan(0.5 * (a + b))
                l2 = 0.17 * s2 / (s2 + 0.13) * (1.0 - cos_phi * tb * tb)
                for ch in range(3):
                    r = F64(rho[ch])
                    out.append(Float(dr.maximum(r * (l1 + r * l2), 0.0) / dr.pi * lz))
            return mi.Color3f(out[0], out[1], out[2])

        def to_string(self):
            return f"InvrenderOrenNayar[qualitative={self.qualitative}]"

    def gaussian_norm(m):
        b = dr.minimum(6.0 * m, 0.5 * math.pi)
        total = Float(0.0)
        for x, w in zip(GL_NODES, GL_WEIGHTS, strict=True):
            t = b * x
            total += w * dr.exp(-dr.square(t / m)) * dr.sin(2.0 * t) * 0.5
        return 2.0 * math.pi * b * total

    def tan2(c):
        c = dr.maximum(c, COS_EPS)
        return dr.maximum((1.0 - c * c) / (c * c), 0.0)

    def g1(dist, c, alpha):
        t2 = tan2(c)
        if dist == "ggx":
            g = 2.0 / (1.0 + dr.sqrt(1.0 + alpha * alpha * t2))
        else:
            a = dr.rsqrt(dr.maximum(alpha * alpha * t2, TINY))
            g = dr.select(a >= 1.6, 1.0,
                          (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a))
        return dr.select(c > 0, g, 0.0)

    def smith_lambda(dist, c, alpha):
        if dist == "ggx":
            return 0.5 * (dr.sqrt(1.0 + alpha * alpha * tan2(c)) - 1.0)
        return 1.0 / dr.maximum(g1(dist, dr.maximum(c, COS_EPS), alpha), TINY) - 1.0

    class CookTorrance(_Base):
        def __init__(self, props):
            super().__init__(props)
            self.dist = str(props.get("distribution", "beckmann"))
            self.geom = str(props.get("geometry", "vcavity"))
            self.fres = str(props.get("fresnel", "schlick"))
            if self.dist not in ("beckmann", "ggx", "gaussian"):
                raise ValueError(f"invrender_cook_torrance: unknown distribution {self.dist!r}")
            if self.geom not in ("vcavity", "smith", "smith_correlated"):
                raise ValueError(f"invrender_cook_torrance: unknown geometry {self.geom!r}")
            if self.geom != "vcavity" and self.dist == "gaussian":
                raise ValueError("invrender_cook_torrance: Smith shadowing needs beckmann/ggx")
            if self.fres not in ("none", "schlick", "dielectric", "conductor"):
                raise ValueError(f"invrender_cook_torrance: unknown fresnel {self.fres!r}")
            self.k_s = float(props.get("k_s", 1.0))
            self.albedo = tex(props, "albedo", 0.5)
            self.roughness = tex(props, "roughness", 0.5)
            self.f0 = tex(props, "f0", 0.04)
            self.eta = tex(props, "eta", 1.5)
            self.k = tex(props, "k", 0.0)

        def fresnel(self, si, c, active):
            c = dr.clip(c, 0.0, 1.0)
            if self.fres == "none":
                return mi.Color3f(1.0)
            if self.fres == "schlick":
                f0 = self.f0.eval(si, active)
                m = 1.0 - c
                return f0 + (1.0 - f0) * (m * m * m * m * m)
            eta = self.eta.eval(si, active)
            if self.fres == "dielectric":
                g2 = eta * eta - 1.0 + c * c
                g = dr.sqrt(dr.maximum(g2, 0.0))
                a = (g - c) / dr.maximum(g + c, TINY)
                b = (c * (g + c) - 1.0) / dr.maximum(c * (g - c) + 1.0, TINY)
                return dr.select(g2 > 0, 0.5 * a * a * (1.0 + b * b), 1.0)
            k = self.k.eval(si, active)
            c2 = c * c
            s2 = 1.0 - c2
            t1 = eta * eta - k * k - s2
            ab = dr.sqrt(dr.maximum(t1 * t1 + 4.0 * eta * eta * k * k, 0.0))
            a = dr.sqrt(dr.maximum(0.5 * (ab + t1), 0.0))
            rs = (ab + c2 - 2.0 * c * a) / (ab + c2 + 2.0 * c * a)
            rp = rs * (ab * c2 + s2 * s2 - 2.0 * c * a * s2) / (ab * c2 + s2 * s2
                                                                 + 2.0 * c * a * s2)
            return 0.5 * (rs + rp)

        def f_cos(self, si, wo, active):
            wi = si.wi
            cl, cv = wo.z, wi.z
            value = mi.Color3f(0.0)
            if self.k_s != 1.0:
                value += self.albedo.eval(si, active) * ((1.0 - self.k_s) / dr.pi)
            if self.k_s != 0.0:
                r = self.roughness.eval_1(si, active)
                alpha = dr.maximum(r * r, ALPHA_MIN)
                h = half_vector(wi, wo)
                ch = h.z
                lh = dr.dot(wo, h)
                a2 = alpha * alpha
                # In the local frame sin²θ_h = hx² + hy² exactly (no 1 − cos² cancellation).
                s2 = h.x * h.x + h.y * h.y
                if self.dist == "beckmann":
                    c = dr.maximum(ch, COS_EPS)
                    c2 = c * c
                    d = dr.exp(-(s2 / c2) / a2) / (dr.pi * a2 * c2 * c2)
                elif self.dist == "ggx":
                    den = s2 / a2 + ch * ch
                    d = 1.0 / (dr.pi * a2 * den * den)
                else:
                    theta = dr.atan2(safe_sqrt(h.x * h.x + h.y * h.y), ch)
                    d = dr.exp(-dr.square(theta / alpha)) / gaussian_norm(alpha)
                d = dr.select(ch > 0, d, 0.0)
                if self.geom == "vcavity":
                    two = 2.0 * dr.maximum(ch, 0.0) / dr.maximum(lh, COS_EPS)
                    g = dr.minimum(1.0, dr.minimum(two * dr.maximum(cv, 0.0),
                                                   two * dr.maximum(cl, 0.0)))
                elif self.geom == "smith":
                    g = g1(self.dist, cl, alpha) * g1(self.dist, cv, alpha)
                else:
                    g = 1.0 / (1.0 + smith_lambda(self.dist, cl, alpha)
                               + smith_lambda(self.dist, cv, alpha))
                spec = d * g / (4.0 * dr.maximum(cl, COS_EPS) * dr.maximum(cv, COS_EPS))
                value += self.fresnel(si, lh, active) * (self.k_s * spec)
            return value * cl

        def to_string(self):
            return (f"InvrenderCookTorrance[D={self.dist}, G={self.geom}, F={self.fres}, "
                    f"k_s={self.k_s}]")

    class Ward(_Base):
        def __init__(self, props):
            super().__init__(props)
            self.albedo = tex(props, "albedo", 0.5)
            self.specular = tex(props, "specular", 0.0)
            self.alpha_x = tex(props, "alpha_x", 0.3)
            self.alpha_y = tex(props, "alpha_y", 0.3)

        def f_cos(self, si, wo, active):
            wi = si.wi
            h = wi + wo
            hn = dr.maximum(h.z, COS_EPS)
            ax = dr.maximum(self.alpha_x.eval_1(si, active), ALPHA_MIN)
            ay = dr.maximum(self.alpha_y.eval_1(si, active), ALPHA_MIN)
            e = (dr.square(h.x / ax) + dr.square(h.y / ay)) / (hn * hn)
            lobe = dr.squared_norm(h) / (dr.pi * ax * ay * dr.square(hn * hn)) * dr.exp(-e)
            f = self.albedo.eval(si, active) / dr.pi + self.specular.eval(si, active) * lobe
            return f * wo.z

        def to_string(self):
            return "InvrenderWard[]"

    class _SampledEmitter(mi.Emitter):
        """An emitter reached only through ``sample_direction`` (a delta position or
        an invisible volume): no pdf for other strategies, nothing seen by rays."""

        def pdf_direction(self, it, ds, active=True):
            return Float(0.0)

        def eval_direction(self, it, ds, active=True):
            return mi.Color3f(0.0)

        def eval(self, si, active=True):
            return mi.Color3f(0.0)

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys=None):
            pass

    class AttenuatedPoint(_SampledEmitter):
        def __init__(self, props):
            mi.Emitter.__init__(self, props)
            p = props.get("position")
            self.position = mi.ScalarPoint3f(float(p[0]), float(p[1]), float(p[2]))
            self.intensity = props.get_emissive_texture("intensity") \
                if "intensity" in props else None
            self.kc = float(props.get("kc", 0.0))
            self.kl = float(props.get("kl", 0.0))
            self.kq = float(props.get("kq", 1.0))
            self.m_flags = mi.EmitterFlags.DeltaPosition

        def sample_direction(self, it, sample, active=True):
            ds = zeros(mi.DirectionSample3f)
            ds.p = mi.Point3f(self.position)
            ds.time = it.time
            ds.pdf = Float(1.0)
            ds.delta = mi.Bool(True)
            ds.emitter = mi.EmitterPtr(self) if hasattr(mi, "EmitterPtr") else self
            d = ds.p - it.p
            d2 = dr.squared_norm(d)
            dist = dr.sqrt(d2)
            ds.d = d / dist
            ds.dist = dist
            si = zeros(mi.SurfaceInteraction3f)
            inten = self.intensity.eval(si, active) if self.intensity is not None \
                else mi.Color3f(1.0)
            falloff = 1.0 / dr.maximum(self.kc + self.kl * dist + self.kq * d2, 1e-12)
            return ds, dr.select(active, inten * falloff, 0.0)

        def bbox(self):
            return mi.ScalarBoundingBox3f(self.position)

        def to_string(self):
            return (f"InvrenderPoint[kc={self.kc}, kl={self.kl}, kq={self.kq}]")

    class Volume(_SampledEmitter):
        def __init__(self, props):
            mi.Emitter.__init__(self, props)
            self.shape = str(props.get("shape", "sphere"))
            c = props.get("center")
            self.center = mi.ScalarPoint3f(float(c[0]), float(c[1]), float(c[2]))
            if self.shape == "sphere":
                self.radius = float(props.get("radius", 1.0))
                self.half = mi.ScalarVector3f(self.radius)
                self.bound = self.radius
            elif self.shape == "box":
                h = props.get("half_size")
                self.half = mi.ScalarVector3f(float(h[0]), float(h[1]), float(h[2]))
                self.bound = float(dr.norm(self.half))
            else:
                raise ValueError(f"invrender_volume: shape must be 'box' or 'sphere', "
                                 f"not {self.shape!r}")
            self.emission = props.get_emissive_texture("emission")
            self.m_flags = mi.EmitterFlags.Empty

        def chord(self, o, d):
            """``(t_entry, length)`` of the ray ``o + t d`` (``t ≥ 0``) in the volume."""
            c = mi.Point3f(self.center)
            if self.shape == "sphere":
                oc = c - o
                b = dr.dot(oc, d)
                disc = b * b - (dr.squared_norm(oc) - self.radius * self.radius)
                s = dr.sqrt(dr.maximum(disc, 0.0))
                t0 = dr.maximum(b - s, 0.0)
                t1 = b + s
                length = dr.select(disc > 0, dr.maximum(t1 - t0, 0.0), 0.0)
                return t0, length
            lo = c - mi.Vector3f(self.half)
            hi = c + mi.Vector3f(self.half)
            inv = dr.rcp(d)
            ta = (lo - o) * inv
            tb = (hi - o) * inv
            tmin = dr.minimum(ta, tb)
            tmax = dr.maximum(ta, tb)
            t0 = dr.maximum(dr.maximum(dr.maximum(tmin.x, tmin.y), tmin.z), 0.0)
            t1 = dr.minimum(dr.minimum(tmax.x, tmax.y), tmax.z)
            return t0, dr.maximum(t1 - t0, 0.0)

        def sample_direction(self, it, sample, active=True):
            c = mi.Point3f(self.center)
            oc = c - it.p
            dist2 = dr.squared_norm(oc)
            dist = dr.sqrt(dist2)
            sin2 = self.bound * self.bound / dr.maximum(dist2, TINY)
            cos_max = dr.select(sin2 < 1.0, dr.sqrt(dr.maximum(1.0 - sin2, 0.0)), -1.0)
            local = mi.warp.square_to_uniform_cone(sample, cos_max)
            d = mi.Frame3f(oc / dist).to_world(local)
            pdf = mi.warp.square_to_uniform_cone_pdf(local, cos_max)
            t0, length = self.chord(it.p, d)
            ds = zeros(mi.DirectionSample3f)
            ds.d = d
            ds.dist = dr.maximum(t0, 1e-4)
            ds.p = it.p + d * ds.dist
            ds.n = -d
            ds.time = it.time
            ds.pdf = pdf
            ds.delta = mi.Bool(False)
            ds.emitter = mi.EmitterPtr(self) if hasattr(mi, "EmitterPtr") else self
            si = zeros(mi.SurfaceInteraction3f)
            w = self.emission.eval(si, active) * (length / dr.maximum(pdf, TINY))
            return ds, dr.select(active & (length > 0), w, 0.0)

        def bbox(self):
            c, h = self.center, self.half
            return mi.ScalarBoundingBox3f(c - h, c + h)

        def to_string(self):
            return f"InvrenderVolume[shape={self.shape}]"

    return {"invrender_phong": Phong, "invrender_oren_nayar": OrenNayar,
            "invrender_cook_torrance": CookTorrance, "invrender_ward": Ward,
            "invrender_point": AttenuatedPoint, "invrender_volume": Volume}
