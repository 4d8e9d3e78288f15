// The app's shell, as Foxglove Studio's web build (packages/studio-web) has it: App with the Foxglove
// WebSocket data source, an in-memory app configuration and layout storage, and the tiwm-view layout
// (layout.json) selected, so that every /view/* channel has a panel.
(async function main() {
  const { App, FoxgloveWebSocketDataSourceFactory, AppSetting, initI18n, waitForFonts } = window;
  const layout = await (await fetch("/layout.json")).json();
  const values = {
    [AppSetting.LAUNCH_PREFERENCE]: "web",
    [AppSetting.SHOW_OPEN_DIALOG_ON_STARTUP]: false,
    [AppSetting.TELEMETRY_ENABLED]: false,
    [AppSetting.CRASH_REPORTING_ENABLED]: false,
    [AppSetting.UPDATES_ENABLED]: false,
    [AppSetting.HIDE_SIGN_IN_PROMPT]: true,
  };
  const listeners = {};
  const appConfiguration = {
    get: (key) => values[key],
    set: async (key, value) => {
      values[key] = value;
      (listeners[key] || []).forEach((cb) => cb(value));
    },
    addChangeListener: (key, cb) => (listeners[key] = [...(listeners[key] || []), cb]),
    removeChangeListener: (key, cb) => (listeners[key] = (listeners[key] || []).filter((x) => x !== cb)),
  };
  const now = new Date().toISOString();
  const stored = new Map([
    [layout.id, {
      id: layout.id, name: layout.name, permission: "CREATOR_WRITE",
      baseline: { data: layout.data, savedAt: now }, working: undefined, syncInfo: undefined,
    }],
  ]);
  const layoutStorage = {
    list: async () => [...stored.values()],
    get: async (_ns, id) => stored.get(id),
    put: async (_ns, l) => (stored.set(l.id, l), l),
    delete: async (_ns, id) => void stored.delete(id),
    importLayouts: async () => {},
    migrateUnnamespacedLayouts: async () => {},
  };
  localStorage.setItem("studio.profile-data", JSON.stringify({ currentLayoutId: layout.id }));
  const noExtensions = (namespace) => ({
    namespace,
    getExtensions: async () => [],
    loadExtension: async () => "",
    installExtension: async () => { throw new Error("no extensions here"); },
    uninstallExtension: async () => {},
  });
  await initI18n();
  await waitForFonts();
  window.ReactDOM.render(
    window.React.createElement(App, {
      deepLinks: [window.location.href],
      dataSources: [new FoxgloveWebSocketDataSourceFactory()],
      appConfiguration,
      layoutStorage,
      extensionLoaders: [noExtensions("local")],
      enableGlobalCss: true,
    }),
    document.getElementById("root"),
  );
})().catch((error) => {
  document.body.dataset.appError = String(error && error.stack || error);
  console.error("tiwm app shell:", error);
});
